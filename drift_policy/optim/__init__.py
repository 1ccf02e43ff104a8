"""Optimizers across rank changes: rebinding replaced tensors (:mod:`.rebind`) and carrying
their gradient statistics (:mod:`.transport`)."""

from drift_policy.optim.rebind import (
    FIRST_MOMENT_KEYS,
    MOMENT_POLICIES,
    SECOND_MOMENT_KEYS,
    MomentPolicy,
    check_optimizer,
    rebind_optimizer,
)

__all__ = [
    "FIRST_MOMENT_KEYS",
    "MOMENT_POLICIES",
    "SECOND_MOMENT_KEYS",
    "MomentPolicy",
    "check_optimizer",
    "rebind_optimizer",
]
