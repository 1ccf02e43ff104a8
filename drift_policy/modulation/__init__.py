"""DRIFT rank modulation: SVD-split layers (:mod:`.layer`), how they are split (:mod:`.split`),
how they compute (:mod:`.paths`), and the model-level API (:mod:`.modulate`)."""

from drift_policy.modulation.layer import PATH_CHOICES, RankModulated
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

__all__ = [
    "PATH_CHOICES",
    "RankModulated",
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
