"""Finding the layers an adapter replaces, and swapping them in (shared by ``modulate`` and
``inject_lora``)."""

from __future__ import annotations

import fnmatch
from collections.abc import Iterable, Sequence
from typing import TypeVar

from torch import nn

from drift_policy.adapted.layer import AdaptedLayer
from drift_policy.adapted.spec import SUPPORTED_TYPES
from drift_policy.exceptions import (
    AlreadyModulatedError,
    ExcludePatternError,
    NoModulatedLayerError,
    UnsupportedLayerError,
)

L = TypeVar("L", bound=AdaptedLayer)


def layers_of(model: nn.Module, kind: type[L]) -> list[tuple[str, L]]:
    """``(name, layer)`` for every layer of ``kind`` in ``model``, in module order."""
    return [(n, m) for n, m in model.named_modules() if isinstance(m, kind)]


def require_layers(model: nn.Module, kind: type[L], caller: str, what: str) -> list[tuple[str, L]]:
    """:func:`layers_of`, or NoModulatedLayerError when there is none (``what``: how the
    message names the missing layers)."""
    found = layers_of(model, kind)
    if not found:
        raise NoModulatedLayerError(f"{caller}: {type(model).__name__} holds no {what}")
    return found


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


def adapted_layer_names(model: nn.Module) -> list[str]:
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
    already = adapted_layer_names(model)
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
