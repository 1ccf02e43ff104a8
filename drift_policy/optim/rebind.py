"""Keep an existing optimizer (and with it any LR scheduler) consistent across rank changes.

A rank change replaces a layer's trainable tensors (``weight``, or ``u``, ``s``, ``vh``) by new
ones. :func:`rebind_optimizer` then edits the optimizer in place:

- each replaced tensor is removed from its param group and the new tensors take its place
  (same group, same position), so the number of param groups never grows, every group keeps
  its current ``lr`` and hyperparameters, and an LR scheduler attached to the optimizer keeps
  stepping (it only reads and writes ``group["lr"]``). A layer none of whose tensors was in the
  optimizer stays out of it;
- ``moments="project"`` (the default) carries the optimizer state over: first moments
  (``exp_avg``, ``momentum_buffer``, ``grad_avg``) linearly, second moments (``exp_avg_sq``,
  ``max_exp_avg_sq``, ``square_avg``, ``sum``) with squared coefficients, then floored so that
  Adam's bias-corrected ``v >= m^2`` (see :mod:`drift_policy.optim.transport`); the step
  count is kept. ``moments="reset"`` drops the state of re-split layers: their tensors start
  as fresh Adam parameters (step 0, zero moments).

If the optimizer was built from ``model.parameters()``, its parameter order afterwards is again
``model.parameters()``'s order, so ``optimizer.state_dict()`` restores into a fresh optimizer
built the same way on a model restored from ``model.state_dict()``.

Which optimizers are carried: every ``torch.optim`` optimizer whose per-element state is among
the keys above, in any implementation (for-loop, ``foreach=True``, ``fused=True``: the state
layout is the same): Adam, AdamW (``amsgrad`` too), NAdam, RAdam, SGD with momentum, RMSprop
(its momentum buffer, which holds preconditioned steps rather than gradients, restarts at zero;
centered RMSprop's variance is kept non-negative), Adagrad. Scalar state (``step``, NAdam's
``mu_product``) is kept. Any other per-element state (Adamax's ``exp_inf``, Adadelta's
``acc_delta``, ...) raises :class:`~drift_policy.OptimizerStateError` before anything changes;
pass ``moments="reset"`` to start those tensors fresh instead.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal

import torch
from torch import Tensor, nn

from drift_policy.adapted.layer import Replacement
from drift_policy.exceptions import DriftPolicyError, OptimizerStateError
from drift_policy.optim.transport import (
    MomentMap,
    TrainableFactors,
    compute_dtype,
    floor_second_moment,
)

MomentPolicy = Literal["project", "reset"]
MOMENT_POLICIES = ("project", "reset")
FIRST_MOMENT_KEYS = frozenset({"exp_avg", "momentum_buffer", "grad_avg"})
SECOND_MOMENT_KEYS = frozenset({"exp_avg_sq", "max_exp_avg_sq", "square_avg", "sum"})


def check_optimizer(
    optimizer: object, moments: str, tensors: Iterable[Tensor] | None = None
) -> None:
    """Raise before any change if ``optimizer`` or its state cannot be carried over."""
    if not isinstance(optimizer, torch.optim.Optimizer):
        raise DriftPolicyError(
            f"optimizer must be a torch.optim.Optimizer, got {type(optimizer).__name__}"
        )
    if moments not in MOMENT_POLICIES:
        raise ValueError(f"moments must be one of {MOMENT_POLICIES}, got {moments!r}")
    if moments == "reset":
        return
    watched = None if tensors is None else {id(t) for t in tensors}
    for param, state in optimizer.state.items():
        if watched is not None and id(param) not in watched:
            continue
        for key, value in state.items():
            if key in FIRST_MOMENT_KEYS or key in SECOND_MOMENT_KEYS:
                continue
            if isinstance(value, Tensor) and value.dim() > 0:
                raise OptimizerStateError(
                    f"{type(optimizer).__name__} state entry {key!r} (shape "
                    f"{tuple(value.shape)}) has no known rule for carrying it across a rank "
                    "change; use moments='reset'"
                )


def _factors(tensors: dict[str, nn.Parameter], dtype: torch.dtype) -> TrainableFactors | None:
    if "weight" in tensors:
        return None
    return tuple(tensors[k].detach().to(dtype) for k in ("u", "s", "vh"))  # type: ignore[return-value]


def carry_state(optimizer: torch.optim.Optimizer, change: Replacement, group: dict) -> dict:
    """Optimizer state for the new tensors of ``change`` (name -> state dict)."""
    states = {name: optimizer.state.get(p, {}) for name, p in change.old.items()}
    keys = {k for state in states.values() for k in state}
    if not keys:
        return {}
    m = change.layer.matrix_shape[0]
    dtype = compute_dtype(next(iter(change.old.values())).dtype)
    moment_map = MomentMap(_factors(change.old, dtype), _factors(change.new, dtype))
    out: dict[str, dict] = {name: {} for name in change.new}
    for key in sorted(keys):
        values = {name: state.get(key) for name, state in states.items()}
        present = {n: v for n, v in values.items() if isinstance(v, Tensor)}
        if key == "momentum_buffer" and isinstance(optimizer, torch.optim.RMSprop):
            # RMSprop's buffer accumulates preconditioned steps, not gradients: no rule carries
            # it; it starts at zero (a few steps rebuild it).
            for name, target in change.new.items():
                out[name][key] = torch.zeros_like(target, memory_format=torch.contiguous_format)
            continue
        if key in FIRST_MOMENT_KEYS or key in SECOND_MOMENT_KEYS:
            if not present:
                continue
            inputs = {}
            for name, param in change.old.items():
                value = present.get(name)
                value = torch.zeros_like(param) if value is None else value
                value = value.detach().to(dtype)
                inputs[name] = value.reshape(m, -1) if name == "weight" else value
            carry = moment_map.linear if key in FIRST_MOMENT_KEYS else moment_map.quadratic
            for name, value in carry(inputs).items():
                target = change.new[name]
                out[name][key] = value.to(target.dtype).reshape(target.shape).contiguous()
        else:  # scalars such as "step": keep the largest
            finite = [v for v in values.values() if v is not None]
            if finite:
                best = max(finite, key=float)
                for name in out:
                    out[name][key] = best.clone() if isinstance(best, Tensor) else best
    betas = group.get("betas")
    for state in out.values():
        if betas is not None and "exp_avg" in state and "exp_avg_sq" in state:
            step = float(state.get("step", 0))
            state["exp_avg_sq"] = floor_second_moment(
                state["exp_avg"], state["exp_avg_sq"], step, tuple(betas)
            )
            if "max_exp_avg_sq" in state:
                state["max_exp_avg_sq"] = torch.maximum(
                    state["max_exp_avg_sq"], state["exp_avg_sq"]
                )
        if "grad_avg" in state and "square_avg" in state:  # centered RMSprop: variance >= 0
            state["square_avg"] = torch.maximum(state["square_avg"], state["grad_avg"].square())
    return out


def _positions(optimizer: torch.optim.Optimizer) -> dict[int, tuple[int, int]]:
    return {
        id(p): (g, i)
        for g, group in enumerate(optimizer.param_groups)
        for i, p in enumerate(group["params"])
    }


def rebind_optimizer(
    optimizer: torch.optim.Optimizer,
    changes: Iterable[Replacement],
    moments: MomentPolicy = "project",
) -> None:
    """Replace the re-split tensors of ``changes`` inside ``optimizer`` (see module doc)."""
    changes = list(changes)
    check_optimizer(optimizer, moments, (p for c in changes for p in c.old.values()))
    for change in changes:
        where = _positions(optimizer)
        found = [(name, where[id(p)]) for name, p in change.old.items() if id(p) in where]
        if not found:
            continue
        group_index = found[0][1][0]
        position = min(i for _, (g, i) in found if g == group_index)
        group = optimizer.param_groups[group_index]
        state = carry_state(optimizer, change, group) if moments == "project" else {}
        if set(change.old) == set(change.new):
            for name, (g, i) in found:
                optimizer.param_groups[g]["params"][i] = change.new[name]
        else:
            old_ids = {id(p) for p in change.old.values()}
            for g in optimizer.param_groups:
                g["params"] = [p for p in g["params"] if id(p) not in old_ids]
            group["params"][position:position] = list(change.new.values())
        for param in change.old.values():
            optimizer.state.pop(param, None)
        for name, param in change.new.items():
            if state.get(name):
                optimizer.state[param] = state[name]
