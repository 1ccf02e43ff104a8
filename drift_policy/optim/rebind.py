"""Keep an existing optimizer (and with it any LR scheduler) consistent across rank changes.

A rank change replaces a layer's trainable tensors (``weight``, or ``u``, ``s``, ``vh``) by new
ones. :func:`rebind_optimizer` then edits the optimizer in place:

- each replaced tensor is removed from its param group and the new tensors take its place
  (same group, same position), so the number of param groups never grows, every group keeps
  its current ``lr`` and hyperparameters, and an LR scheduler attached to the optimizer keeps
  stepping (it only reads and writes ``group["lr"]``). A layer none of whose tensors was in the
  optimizer stays out of it;
- ``moments="project"`` (the default) carries the optimizer state over through the maps of
  each change's :class:`~drift_policy.modulation.rank_change.RankChange`: first moments
  (``exp_avg``, ``momentum_buffer``, ``grad_avg``) linearly, second moments (``exp_avg_sq``,
  ``max_exp_avg_sq``, ``square_avg``, ``sum``) with squared coefficients, then floored so that
  Adam's bias-corrected ``v >= m^2`` (:func:`~drift_policy.optim.transport.floor_second_moment`);
  the step count is kept. ``moments="reset"`` drops the state of re-split layers: their
  tensors start as fresh Adam parameters (step 0, zero moments). LoRA changes have no moment
  maps (their adapters are new) and are always rebound with ``"reset"``.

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

import enum
import warnings
from collections.abc import Iterable, Sequence
from typing import Final, Literal

import torch
from torch import Tensor, nn

from drift_policy.adapted.layer import Replacement
from drift_policy.exceptions import DriftPolicyError, DriftPolicyWarning, OptimizerStateError
from drift_policy.optim.transport import floor_second_moment


class _NotGiven(enum.Enum):
    NOT_GIVEN = "NOT_GIVEN"

    def __repr__(self) -> str:
        return "NOT_GIVEN"


#: The default of every ``optimizer=`` argument: the caller did not say. ``optimizer=None``
#: says "no optimizer holds these parameters"; the rank changes used during training
#: (``set_rank``, ``reorthonormalize``, ``set_lora_rank``) warn only when it was not said.
NOT_GIVEN: Final = _NotGiven.NOT_GIVEN
#: What ``optimizer=`` accepts.
OptimizerArg = torch.optim.Optimizer | None | Literal[_NotGiven.NOT_GIVEN]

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


def carry_state(optimizer: torch.optim.Optimizer, change: Replacement, group: dict) -> dict:
    """Optimizer state for the new tensors of ``change`` (name -> state dict)."""
    states = {name: optimizer.state.get(p, {}) for name, p in change.old.items()}
    keys = {k for state in states.values() for k in state}
    if not keys:
        return {}
    rank_change = change.rank_change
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
            assert rank_change is not None  # rebind_optimizer checked it
            inputs = {
                name: torch.zeros_like(param) if present.get(name) is None else present[name]
                for name, param in change.old.items()
            }
            first = key in FIRST_MOMENT_KEYS
            carry = rank_change.carry_first if first else rank_change.carry_second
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
    if moments == "project":
        for change in changes:
            held = any(
                key in FIRST_MOMENT_KEYS or key in SECOND_MOMENT_KEYS
                for p in change.old.values()
                for key in optimizer.state.get(p, {})
            )
            if held and change.rank_change is None:
                raise OptimizerStateError(
                    f"rebind_optimizer: the change of {change.name!r} ({change}) has no moment "
                    "maps to carry its optimizer state (a LoRA change: the adapters are new); "
                    "use moments='reset'"
                )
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


def optimizer_given(optimizer: OptimizerArg) -> bool:
    """Whether ``optimizer=`` names an optimizer (neither None nor left out)."""
    return optimizer is not None and optimizer is not NOT_GIVEN


def rebind_or_warn(
    optimizer: OptimizerArg,
    changes: list[Replacement],
    moments: MomentPolicy,
    caller: str,
    layers: Sequence[nn.Module],
    warn: bool,
    stacklevel: int,
) -> None:
    """What follows a change of trainable tensors: rebind a given optimizer; with
    ``optimizer=None`` nothing; left out (and ``warn``), a :class:`DriftPolicyWarning` once per
    model (marked on ``layers``, the model's adapted layers) if trainable tensors were replaced.
    ``stacklevel`` points the warning at the user's call."""
    if optimizer_given(optimizer):
        rebind_optimizer(optimizer, changes, moments)  # type: ignore[arg-type]
        return
    if optimizer is None or not warn:
        return
    if not any(p.requires_grad for c in changes for p in c.old.values()):
        return  # nothing trainable was replaced: no optimizer can miss it
    if any(getattr(layer, "_warned_no_optimizer", False) for layer in layers):
        return
    for layer in layers:
        layer._warned_no_optimizer = True
    warnings.warn(
        f"{caller} replaced the trainable tensors of {len(changes)} layer(s) without "
        "optimizer=: an optimizer built before keeps updating the old tensors, which are no "
        "longer in the model, and never sees the new ones. Pass optimizer=opt (or call "
        "drift_policy.rebind_optimizer(opt, changes) with the returned changes), or "
        "optimizer=None if no optimizer holds this model's parameters. Warned once per model.",
        DriftPolicyWarning,
        stacklevel=stacklevel + 1,
    )
