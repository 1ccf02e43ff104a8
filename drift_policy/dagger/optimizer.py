"""The run's optimizer and its parameter order, in one place.

Rank changes replace parameters inside the optimizer's param groups, so after a few of them
the optimizer's order is no longer a fresh ``policy.parameters()`` order. A checkpoint
therefore saves the order (parameter names per group) with the optimizer state, and a resumed
run rebuilds the optimizer in that order before loading the state, so that every moment lands
on the tensor it belongs to.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn


def make_optimizer(
    policy: nn.Module, lr: float, fused: bool, order: list[list[str]] | None = None
) -> torch.optim.Optimizer:
    """Adam over ``policy``'s parameters (fused when asked); ``order`` (what
    :func:`parameter_order` returned) rebuilds a checkpointed optimizer's layout."""
    kwargs: dict[str, Any] = {"lr": lr}
    if fused:
        kwargs["fused"] = True
    if order is None:
        return torch.optim.Adam(policy.parameters(), **kwargs)
    params = dict(policy.named_parameters())
    missing = [name for group in order for name in group if name not in params]
    if missing:
        raise ValueError(f"the checkpoint's optimizer holds unknown parameters {missing[:5]}")
    groups = [{"params": [params[name] for name in group]} for group in order]
    return torch.optim.Adam(groups, **kwargs)


def parameter_order(optimizer: torch.optim.Optimizer, policy: nn.Module) -> list[list[str]]:
    """The names of the optimizer's parameters, per param group, in its order."""
    names = {id(p): n for n, p in policy.named_parameters()}
    return [[names[id(p)] for p in group["params"]] for group in optimizer.param_groups]
