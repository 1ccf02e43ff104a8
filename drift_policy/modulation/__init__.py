"""DRIFT rank modulation: SVD-split layers, the model-level API, and their compute paths."""

from drift_policy.modulation.cost_model import CPU_COST_MODEL, CUDA_COST_MODEL, CostModel
from drift_policy.modulation.layer import RankModulated, Resplit
from drift_policy.modulation.modulate import (
    demodulate,
    max_rank,
    modulate,
    modulated_layers,
    ranks,
    reorthonormalize,
    set_compute_path,
    set_rank,
    trainable_count,
)
from drift_policy.modulation.spec import LayerSpec

__all__ = [
    "CPU_COST_MODEL",
    "CUDA_COST_MODEL",
    "CostModel",
    "LayerSpec",
    "RankModulated",
    "Resplit",
    "demodulate",
    "max_rank",
    "modulate",
    "modulated_layers",
    "ranks",
    "reorthonormalize",
    "set_compute_path",
    "set_rank",
    "trainable_count",
]
