"""Model-level API: put rank-modulated layers into any model, change their rank together, and
take them out again.

    model = modulate(unet)        # in place; every Conv1d becomes rank-modulated (full rank)
    max_rank(model)               # the largest per-layer full rank
    set_rank(model, 256, optimizer=opt)   # re-split every layer at min(256, its own maximum)
    plain = demodulate(model)     # ordinary layers with the effective weights
"""

from __future__ import annotations

import fnmatch
from collections.abc import Callable, Iterable, Sequence

import torch
from torch import nn

from drift_policy.exceptions import (
    AlreadyModulatedError,
    ExcludePatternError,
    InvalidRankError,
    NoModulatedLayerError,
    UnsupportedLayerError,
)
from drift_policy.modulation.adapted import AdaptedLayer
from drift_policy.modulation.layer import PATH_CHOICES, RankModulated, Resplit, check_rank
from drift_policy.modulation.spec import SUPPORTED_TYPES
from drift_policy.optim import MomentPolicy, check_optimizer, rebind_optimizer


def _validate_layer_types(layers: object, caller: str) -> tuple[type[nn.Module], ...]:
    if isinstance(layers, type):
        layers = (layers,)
    if not isinstance(layers, Sequence) or not layers:
        raise UnsupportedLayerError(f"{caller}: layers must be a tuple of types, got {layers!r}")
    for kind in layers:
        if not isinstance(kind, type) or kind not in SUPPORTED_TYPES:
            supported = ", ".join(f"nn.{t.__name__}" for t in SUPPORTED_TYPES)
            raise UnsupportedLayerError(
                f"{caller}: layers entry {kind!r} is not supported; choose among {supported}"
            )
    return tuple(layers)


def _validate_exclude(exclude: object, names: Iterable[str], caller: str) -> tuple[str, ...]:
    if isinstance(exclude, str):
        exclude = (exclude,)
    if not isinstance(exclude, Iterable):
        raise ExcludePatternError(f"{caller}: exclude must be a sequence of names, got {exclude!r}")
    patterns = tuple(exclude)
    all_names = [n for n in names if n]
    for pattern in patterns:
        if not isinstance(pattern, str) or not pattern:
            raise ExcludePatternError(f"{caller}: exclude entry {pattern!r} is not a module name")
        if not any(_matches(pattern, n) for n in all_names):
            raise ExcludePatternError(
                f"{caller}: exclude entry {pattern!r} matches no module of the model"
            )
    return patterns


def _matches(pattern: str, name: str) -> bool:
    return name == pattern or fnmatch.fnmatchcase(name, pattern)


def _is_excluded(name: str, patterns: tuple[str, ...]) -> bool:
    """A module is excluded if its name or the name of any enclosing module matches."""
    parts = name.split(".")
    prefixes = [".".join(parts[: i + 1]) for i in range(len(parts))]
    return any(_matches(p, prefix) for p in patterns for prefix in prefixes)


def _adapted_layers(model: nn.Module) -> list[str]:
    """Names of layers already adapted by this package (rank modulation or LoRA)."""
    return [n for n, m in model.named_modules() if isinstance(m, AdaptedLayer)]


def replace_modules(model: nn.Module, replacements: dict[int, nn.Module]) -> nn.Module:
    """Swap modules (keyed by ``id`` of the old module) wherever they occur in ``model``,
    including shared occurrences; returns the new root if the root itself is replaced."""
    for parent in model.modules():
        for key, child in list(parent._modules.items()):
            if child is not None and id(child) in replacements:
                parent._modules[key] = replacements[id(child)]
    return replacements.get(id(model), model)


def select_targets(
    model: nn.Module,
    layers: Sequence[type[nn.Module]],
    exclude: Sequence[str],
    caller: str,
) -> dict[int, tuple[str, nn.Module]]:
    """The layers ``modulate``/``inject_lora`` would adapt, keyed by ``id``; validates the
    arguments and refuses models that already hold adapted layers."""
    kinds = _validate_layer_types(layers, caller)
    named = list(model.named_modules(remove_duplicate=False))
    patterns = _validate_exclude(exclude, (n for n, _ in named), caller)
    already = _adapted_layers(model)
    if already:
        raise AlreadyModulatedError(
            f"{caller}: the model already holds adapted layers ({already[0]!r}"
            f"{' and more' if len(already) > 1 else ''}); demodulate or merge them first"
        )
    excluded_ids = {id(m) for n, m in named if _is_excluded(n, patterns)}
    targets: dict[int, tuple[str, nn.Module]] = {}
    for name, module in named:
        if isinstance(module, kinds) and id(module) not in excluded_ids:
            targets.setdefault(id(module), (name or "<root>", module))
    if not targets:
        kinds_text = ", ".join(k.__name__ for k in kinds)
        raise NoModulatedLayerError(
            f"{caller}: {type(model).__name__} has no {kinds_text} layer to adapt"
            + (f" outside exclude={list(patterns)}" if patterns else "")
        )
    return targets


def modulate(
    model: nn.Module,
    rank: int | None = None,
    layers: Sequence[type[nn.Module]] = (nn.Conv1d,),
    exclude: Sequence[str] = (),
    optimizer: torch.optim.Optimizer | None = None,
    moments: MomentPolicy = "project",
) -> nn.Module:
    """Replace every layer of a type in ``layers`` by a :class:`RankModulated` layer, in place.

    Walks the whole module tree (attributes, Sequential, ModuleList, ModuleDict; shared layers
    stay shared). ``exclude`` holds module names or ``fnmatch`` patterns (``"final_conv.*"``);
    a module whose name or any enclosing module's name matches stays plain, and a pattern that
    matches no module is an error. ``rank=None`` keeps every layer at full rank, where the
    layer keeps its own weight Parameter and computes exactly what it computed before.
    Returns ``model`` (or the new layer if ``model`` itself is a matching layer).
    """
    targets = select_targets(model, layers, exclude, "modulate")
    wrapped = {key: RankModulated.from_layer(m, n) for key, (n, m) in targets.items()}
    if rank is not None:
        value = check_rank(rank, "modulate")
        top = max(layer.max_rank for layer in wrapped.values())
        if value > top:
            raise InvalidRankError(f"modulate: rank {value} is above the largest layer rank {top}")
    result = replace_modules(model, dict(wrapped))
    if rank is not None:
        set_rank(result, rank, optimizer=optimizer, moments=moments)
    return result


def modulated_layers(model: nn.Module) -> list[tuple[str, RankModulated]]:
    """``(name, layer)`` for every rank-modulated layer, in module order."""
    return [(n, m) for n, m in model.named_modules() if isinstance(m, RankModulated)]


def _require_layers(model: nn.Module, caller: str) -> list[tuple[str, RankModulated]]:
    found = modulated_layers(model)
    if not found:
        raise NoModulatedLayerError(
            f"{caller}: {type(model).__name__} holds no rank-modulated layer; call modulate first"
        )
    return found


def _resplit(
    found: list[tuple[str, RankModulated]],
    operation: Callable[[RankModulated], Resplit | None],
    optimizer: torch.optim.Optimizer | None,
    moments: MomentPolicy,
) -> list[Resplit]:
    """Apply ``operation`` to every layer, then rebind ``optimizer`` (checked beforehand, so
    that a bad optimizer changes nothing)."""
    if optimizer is not None:
        tensors = [t for _, layer in found for t in layer.trainable_tensors().values()]
        check_optimizer(optimizer, moments, tensors)
    changes = []
    for name, layer in found:
        change = operation(layer)
        if change is not None:
            change.name = name
            changes.append(change)
    if optimizer is not None:
        rebind_optimizer(optimizer, changes, moments)
    return changes


def max_rank(model: nn.Module) -> int:
    """The largest full rank min(m, n) over the model's rank-modulated layers."""
    return max(layer.max_rank for _, layer in _require_layers(model, "max_rank"))


def ranks(model: nn.Module) -> dict[str, tuple[int, int]]:
    """``{name: (current rank, maximum rank)}`` of every rank-modulated layer."""
    return {n: (m.current_rank, m.max_rank) for n, m in _require_layers(model, "ranks")}


def set_rank(
    model: nn.Module,
    rank: int,
    optimizer: torch.optim.Optimizer | None = None,
    moments: MomentPolicy = "project",
    force: bool = False,
) -> list[Resplit]:
    """Set every rank-modulated layer to ``min(rank, its maximum)``, up or down.

    Each layer whose rank changes is re-split from its current effective weight (``force``
    re-splits factored layers at an unchanged rank too). With ``optimizer`` the optimizer is
    rebound afterwards (:func:`drift_policy.rebind_optimizer`, with ``moments``). Returns the
    re-split layers.
    """
    found = _require_layers(model, "set_rank")
    value = check_rank(rank, "set_rank")
    top = max(layer.max_rank for _, layer in found)
    if value > top:
        raise InvalidRankError(f"set_rank: rank {value} is above the largest layer rank {top}")
    return _resplit(found, lambda layer: layer.set_rank(value, force=force), optimizer, moments)


def reorthonormalize(
    model: nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    moments: MomentPolicy = "project",
) -> list[Resplit]:
    """Re-orthonormalise every factored layer's ``u`` and ``vh`` by QR, keeping the weights
    (the paper's appendix variant, meant to run after each optimizer step; it is slower and
    the paper saw no gain). The optimizer is rebound like after a rank change."""
    found = _require_layers(model, "reorthonormalize")
    return _resplit(found, RankModulated.reorthonormalize, optimizer, moments)


def trainable_count(model: nn.Module) -> int:
    """Number of trainable numbers (elements of parameters with requires_grad)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def demodulate(model: nn.Module) -> nn.Module:
    """Replace every rank-modulated layer by an ordinary layer with its effective weight.

    In place; returns ``model`` (or the plain layer if ``model`` itself is rank-modulated).
    Outputs are unchanged up to float rounding (exactly, for layers at full rank).
    """
    found = _require_layers(model, "demodulate")
    return replace_modules(model, {id(layer): layer.to_plain() for _, layer in found})


def set_compute_path(model: nn.Module, path: str) -> None:
    """Force every rank-modulated layer to one training path (``"auto"`` restores the cost
    model's choice); meant for tests and benchmarks."""
    if path not in PATH_CHOICES:
        raise ValueError(f"set_compute_path: path must be one of {PATH_CHOICES}, got {path!r}")
    for _, layer in _require_layers(model, "set_compute_path"):
        layer.path = path
