"""Optimizers across rank changes: rebinding replaced tensors (:mod:`.rebind`) and the linear
maps that carry their gradient statistics (:mod:`.transport`, used by
:class:`~drift_policy.modulation.rank_change.RankChange`)."""

from drift_policy.optim.rebind import (
    FIRST_MOMENT_KEYS,
    MOMENT_POLICIES,
    NOT_GIVEN,
    SECOND_MOMENT_KEYS,
    MomentPolicy,
    OptimizerArg,
    check_optimizer,
    rebind_optimizer,
)

__all__ = [
    "FIRST_MOMENT_KEYS",
    "MOMENT_POLICIES",
    "NOT_GIVEN",
    "SECOND_MOMENT_KEYS",
    "MomentPolicy",
    "OptimizerArg",
    "check_optimizer",
    "rebind_optimizer",
]
