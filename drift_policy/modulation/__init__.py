"""DRIFT rank modulation: SVD-split layers (:mod:`.layer`), what a rank change computes and
guarantees (:mod:`.rank_change`, numerics in :mod:`.svd`), how a factored layer computes
(:mod:`.paths`), and the model-level API (:mod:`.modulate`)."""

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
