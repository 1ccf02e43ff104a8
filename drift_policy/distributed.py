"""Data-parallel training (``DistributedDataParallel``) of adapted models, across rank changes.

DDP registers a model's trainable parameters, with their gradient hooks and buckets, when it
is constructed. A rank change (:func:`drift_policy.set_rank`), LoRA injection, merging or
re-injection replaces trainable tensors, and the wrapper built before it keeps reducing the
old ones: with ``find_unused_parameters=False`` the next forward fails ("Expected to have
finished reduction in the prior iteration"), with ``True`` the new tensors are never averaged
and the processes drift apart without an error (measured: effective weights 0.016 apart after
two steps on two processes). So after every such change each process builds a fresh wrapper
around the same module, with the same constructor settings; parameters keep their identity,
so the optimizer (rebound by the change itself) and its state carry on exactly as in one
process.

    from drift_policy import distributed

    ddp = distributed.wrap(model, device_ids=[local_rank])   # DDP that remembers its settings
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    ...
    ddp = distributed.set_rank(ddp, 256, optimizer=opt)     # same call on every process
    ddp = distributed.inject_lora(ddp, 16, optimizer=opt)   # LoRA: injection, merge, re-injection
    scheduler = drift_policy.RankScheduler(ddp.module, schedule, optimizer=opt)
    scheduler.step()
    ddp = distributed.rewrap(ddp)        # a fresh wrapper only if the trainable tensors changed

Each change here (:func:`set_rank`, :func:`reorthonormalize`, :func:`inject_lora`,
:func:`set_lora_rank`, :func:`merge_lora`) only re-wraps: it calls the library function of the
same name on the wrapped module with the same arguments, ``optimizer=`` included (so the
optimizer is rebound, and the ``optimizer=None`` / left-out rule holds, exactly as in one
process), then :func:`rewrap`. Each returns the module to train with from now on: the fresh
wrapper (or the same one if nothing it registered changed). The library function's
:class:`~drift_policy.Replacement` records are not returned: with ``optimizer=`` they are not
needed. Every call takes a DDP wrapper or a plain module (it then acts on the module and
returns it), so one training loop serves one process and many.

A wrapper made by :func:`wrap` checks before each forward that its registered parameters are
still the module's trainable ones and raises :class:`~drift_policy.StaleWrapperError`
otherwise. A wrapper made elsewhere (your own ``DistributedDataParallel(...)``, a launcher's)
works too when you pass ``wrap_fn``, the function that wraps a module the way you do
(``lambda m: DistributedDataParallel(m, ...)``).

The wrapper's construction synchronises (collective calls: a shape check and a broadcast of
the parameters and buffers from process 0), so every process must make the same changes in
the same order.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from drift_policy.exceptions import StaleWrapperError
from drift_policy.lora import inject_lora as dp_inject_lora
from drift_policy.lora import merge_lora as dp_merge_lora
from drift_policy.lora import set_lora_rank as dp_set_lora_rank
from drift_policy.modulation import reorthonormalize as dp_reorthonormalize
from drift_policy.modulation import set_rank as dp_set_rank
from drift_policy.optim import NOT_GIVEN, MomentPolicy, OptimizerArg

WrapFn = Callable[[nn.Module], nn.Module]

_FACTORY = "_drift_wrap_fn"  # attributes a wrapper made here carries
_REGISTERED = "_drift_registered"


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a DDP wrapper (``model.module``), or ``model`` itself."""
    return model.module if isinstance(model, DistributedDataParallel) else model


def trainable_parameters(module: nn.Module) -> tuple[nn.Parameter, ...]:
    """The parameters DDP registers for ``module``: those with ``requires_grad``, each once,
    in ``module.parameters()`` order, less those named in ``_ddp_params_and_buffers_to_ignore``
    (DDP's own opt-out)."""
    ignored = set(getattr(module, "_ddp_params_and_buffers_to_ignore", ()))
    return tuple(p for n, p in module.named_parameters() if p.requires_grad and n not in ignored)


def _adopt(ddp: nn.Module, wrap_fn: WrapFn) -> nn.Module:
    """Record how ``ddp`` was made and what it registered, and install the staleness check."""
    if not isinstance(ddp, DistributedDataParallel):
        raise TypeError(f"wrap_fn must return a DistributedDataParallel, got {type(ddp).__name__}")
    setattr(ddp, _FACTORY, wrap_fn)
    setattr(ddp, _REGISTERED, trainable_parameters(ddp.module))
    ddp.register_forward_pre_hook(_check_current)
    return ddp


def _check_current(ddp: nn.Module, args: Any) -> None:
    if not is_current(ddp):
        raise StaleWrapperError(
            "this DistributedDataParallel wrapper was built for other trainable tensors than "
            f"{type(ddp.module).__name__} holds now (a rank change or LoRA injection since): "
            "use the wrapper drift_policy.distributed.set_rank / inject_lora / ... returned, "
            "or call drift_policy.distributed.rewrap(ddp) after changing the model yourself"
        )


def wrap(module: nn.Module, **ddp_kwargs: Any) -> DistributedDataParallel:
    """``DistributedDataParallel(module, **ddp_kwargs)`` that remembers its settings (so that
    :func:`rewrap` rebuilds it the same way) and refuses to run once it is stale."""
    factory = functools.partial(DistributedDataParallel, **ddp_kwargs)
    return _adopt(factory(module), factory)  # type: ignore[return-value]


def registered_parameters(ddp: nn.Module) -> tuple[nn.Parameter, ...]:
    """The parameters a wrapper made by :func:`wrap` (or rebuilt by :func:`rewrap`)
    registered when it was built."""
    if not hasattr(ddp, _REGISTERED):
        raise ValueError(
            f"{type(ddp).__name__} was not made by drift_policy.distributed.wrap or rewrap: "
            "what it registered is not recorded"
        )
    return getattr(ddp, _REGISTERED)


def is_current(ddp: nn.Module) -> bool:
    """Whether a wrapper made here still registers exactly the module's trainable
    parameters (the same tensors, in the same order)."""
    registered = registered_parameters(ddp)
    now = trainable_parameters(ddp.module)
    return len(registered) == len(now) and all(a is b for a, b in zip(registered, now, strict=True))


def _factory(model: nn.Module, wrap_fn: WrapFn | None, caller: str) -> WrapFn | None:
    """How to rebuild ``model``'s wrapper (None for a plain module), checked before anything
    changes."""
    if not isinstance(model, DistributedDataParallel):
        return None
    factory = wrap_fn if wrap_fn is not None else getattr(model, _FACTORY, None)
    if factory is None:
        raise ValueError(
            f"{caller}: this DistributedDataParallel was not made by "
            "drift_policy.distributed.wrap, so its settings are unknown; pass "
            "wrap_fn=lambda m: DistributedDataParallel(m, ...) with your settings"
        )
    return factory


def rewrap(model: nn.Module, wrap_fn: WrapFn | None = None, force: bool = False) -> nn.Module:
    """The wrapper to train ``model``'s module with now: ``model`` itself if its registered
    parameters are still the trainable ones (and not ``force``), else a fresh one around the
    same module, made by ``wrap_fn`` or with the settings :func:`wrap` recorded. (A wrapper
    made elsewhere, whose registration is unknown, is always rebuilt, by ``wrap_fn``; the
    new one is tracked from then on.)

    A plain module (no wrapper) is returned as it is. Every process must call this at the
    same point (building a wrapper is a collective operation).
    """
    factory = _factory(model, wrap_fn, "rewrap")
    if factory is None:
        return model
    if not force and hasattr(model, _REGISTERED) and is_current(model):
        return model
    return _adopt(factory(model.module), factory)


def _apply(
    model: nn.Module, wrap_fn: WrapFn | None, change: Callable[..., Any], *args: Any, **kwargs: Any
) -> nn.Module:
    """``change(module, *args, **kwargs)`` on the wrapped module, then :func:`rewrap` (its
    settings are checked before anything changes)."""
    factory = _factory(model, wrap_fn, change.__name__)
    change(unwrap(model), *args, **kwargs)
    return rewrap(model, factory)


def set_rank(
    model: nn.Module,
    rank: int | Mapping[str, int],
    optimizer: OptimizerArg = NOT_GIVEN,
    moments: MomentPolicy = "project",
    force: bool = False,
    wrap_fn: WrapFn | None = None,
) -> nn.Module:
    """:func:`drift_policy.set_rank` on the wrapped module, then :func:`rewrap`."""
    return _apply(
        model, wrap_fn, dp_set_rank, rank, optimizer=optimizer, moments=moments, force=force
    )


def reorthonormalize(
    model: nn.Module,
    optimizer: OptimizerArg = NOT_GIVEN,
    moments: MomentPolicy = "project",
    wrap_fn: WrapFn | None = None,
) -> nn.Module:
    """:func:`drift_policy.reorthonormalize` on the wrapped module, then :func:`rewrap`."""
    return _apply(model, wrap_fn, dp_reorthonormalize, optimizer=optimizer, moments=moments)


def set_lora_rank(
    model: nn.Module,
    rank: int | Mapping[str, int],
    optimizer: OptimizerArg = NOT_GIVEN,
    generator: torch.Generator | None = None,
    wrap_fn: WrapFn | None = None,
) -> nn.Module:
    """:func:`drift_policy.set_lora_rank` (merge, then fresh adapters) on the wrapped module,
    then :func:`rewrap`. Without ``generator`` the fresh ``down`` factors come from torch's
    global generator: seed it alike on every process (the new wrapper broadcasts process 0's
    values anyway)."""
    return _apply(model, wrap_fn, dp_set_lora_rank, rank, optimizer=optimizer, generator=generator)


def inject_lora(
    model: nn.Module,
    rank: int,
    alpha: float = 1.0,
    layers: Sequence[type[nn.Module]] = (nn.Conv1d,),
    exclude: Sequence[str] = (),
    train_bias: bool = True,
    generator: torch.Generator | None = None,
    optimizer: OptimizerArg = NOT_GIVEN,
    wrap_fn: WrapFn | None = None,
) -> nn.Module:
    """:func:`drift_policy.inject_lora` on the wrapped module, then :func:`rewrap`."""
    return _apply(
        model,
        wrap_fn,
        dp_inject_lora,
        rank,
        alpha=alpha,
        layers=layers,
        exclude=exclude,
        train_bias=train_bias,
        generator=generator,
        optimizer=optimizer,
    )


def merge_lora(
    model: nn.Module,
    optimizer: OptimizerArg = NOT_GIVEN,
    wrap_fn: WrapFn | None = None,
) -> nn.Module:
    """:func:`drift_policy.merge_lora` on the wrapped module, then :func:`rewrap`."""
    return _apply(model, wrap_fn, dp_merge_lora, optimizer=optimizer)
