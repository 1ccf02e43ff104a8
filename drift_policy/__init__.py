"""DRIFT rank modulation for PyTorch Conv1d U-Nets, rank schedulers and DRIFT-DAgger.

import drift_policy
model = drift_policy.modulate(unet)            # every Conv1d becomes rank-modulated
drift_policy.max_rank(model)                   # largest per-layer full rank
drift_policy.set_rank(model, 256, optimizer=opt)   # re-split; the optimizer follows
plain = drift_policy.demodulate(model)         # ordinary layers, same outputs
drift_policy.set_rank(model, drift_policy.relative_ranks(model, 1 / 8), optimizer=opt)

Every function that replaces trainable tensors (``set_rank``, ``reorthonormalize``,
``inject_lora``, ``set_lora_rank``, ``merge_lora``) takes ``optimizer=`` (an optimizer to
rebind, or None for "no optimizer holds these parameters") and returns the
:class:`Replacement` records of the changed layers; ``modulate`` and ``demodulate`` return the
model.

Data-parallel training across rank changes: :mod:`drift_policy.distributed`.
"""

try:
    import torch  # noqa: F401
except ImportError as error:  # the environments half of the distribution works without torch
    raise ImportError(
        "drift_policy needs PyTorch (the torch package), which is not installed: "
        'pip install "drift-mvs[policy]"'
    ) from error

from drift_policy.adapted import Replacement
from drift_policy.ema import EMA
from drift_policy.exceptions import (
    AlreadyModulatedError,
    CheckpointError,
    DriftPolicyError,
    DriftPolicyWarning,
    ExcludePatternError,
    InvalidRankError,
    NoModulatedLayerError,
    OptimizerStateError,
    PolicyInputError,
    ScheduleError,
    StaleWrapperError,
    UnsupportedLayerError,
)
from drift_policy.lora import LoRALayer, inject_lora, lora_layers, merge_lora, set_lora_rank
from drift_policy.modulation import (
    RankModulated,
    demodulate,
    max_rank,
    modulate,
    modulated_layers,
    ranks,
    reorthonormalize,
    set_rank,
    trainable_count,
)
from drift_policy.optim import rebind_optimizer
from drift_policy.rank_policies import (
    EnergyRanks,
    RankPolicy,
    RelativeRanks,
    UniformRanks,
    energy_ranks,
    relative_ranks,
)
from drift_policy.schedules import RankSchedule, RankScheduler

__version__ = "0.3.0"

__all__ = [
    "EMA",
    "AlreadyModulatedError",
    "CheckpointError",
    "DriftPolicyError",
    "DriftPolicyWarning",
    "EnergyRanks",
    "ExcludePatternError",
    "InvalidRankError",
    "LoRALayer",
    "NoModulatedLayerError",
    "OptimizerStateError",
    "PolicyInputError",
    "RankModulated",
    "RankPolicy",
    "RankSchedule",
    "RankScheduler",
    "RelativeRanks",
    "Replacement",
    "ScheduleError",
    "StaleWrapperError",
    "UniformRanks",
    "UnsupportedLayerError",
    "demodulate",
    "energy_ranks",
    "inject_lora",
    "lora_layers",
    "max_rank",
    "merge_lora",
    "modulate",
    "modulated_layers",
    "ranks",
    "rebind_optimizer",
    "relative_ranks",
    "reorthonormalize",
    "set_lora_rank",
    "set_rank",
    "trainable_count",
]
