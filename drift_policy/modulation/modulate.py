"""Model-level API: put rank-modulated layers into any model, change their rank together, and
take them out again.

    model = modulate(unet)        # in place; every Conv1d becomes rank-modulated (full rank)
    max_rank(model)               # the largest per-layer full rank
    set_rank(model, 256, optimizer=opt)   # re-split every layer at min(256, its own maximum)
    plain = demodulate(model)     # ordinary layers with the effective weights

Conventions shared with LoRA (:mod:`drift_policy.lora`): ``modulate`` and ``demodulate`` return
the model; every function that replaces trainable tensors of an adapted model (``set_rank``,
``reorthonormalize``, ``inject_lora``, ``set_lora_rank``, ``merge_lora``) takes ``optimizer=``
and returns the list of :class:`~drift_policy.Replacement` records, one per changed layer.
``optimizer=opt`` rebinds ``opt`` (:func:`drift_policy.rebind_optimizer`); ``optimizer=None``
says that no optimizer holds the model's parameters (a model loaded for evaluation, or one
whose optimizer you build afterwards); leaving it out means "not said", and the rank changes
used during training (``set_rank``, ``reorthonormalize``, ``set_lora_rank``) then warn once per
model if they replaced trainable tensors, because an optimizer built before would keep the old
tensors and never train the new ones.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

from torch import nn

from drift_policy.adapted.layer import Replacement, check_rank
from drift_policy.adapted.select import layers_of, replace_modules, require_layers, select_targets
from drift_policy.exceptions import InvalidRankError
from drift_policy.modulation.layer import PATH_CHOICES, RankModulated
from drift_policy.optim import NOT_GIVEN, MomentPolicy, OptimizerArg, check_optimizer
from drift_policy.optim.rebind import optimizer_given, rebind_or_warn
from drift_policy.rank_policies import resolve_ranks


def modulate(
    model: nn.Module,
    rank: int | None = None,
    layers: Sequence[type[nn.Module]] = (nn.Conv1d,),
    exclude: Sequence[str] = (),
    optimizer: OptimizerArg = NOT_GIVEN,
    moments: MomentPolicy = "project",
) -> nn.Module:
    """Replace every layer of a type in ``layers`` by a :class:`RankModulated` layer, in place.

    Walks the whole module tree (attributes, Sequential, ModuleList, ModuleDict; shared layers
    stay shared). ``exclude`` holds module names or ``fnmatch`` patterns (``"final_conv.*"``);
    a module whose name or any enclosing module's name matches stays plain, and a pattern that
    matches no module is an error. ``rank=None`` keeps every layer at full rank, where the
    layer keeps its own weight Parameter and computes exactly what it computed before. With
    ``rank`` every layer is split at once; pass ``optimizer`` if one already holds the model's
    parameters (modulating first and building the optimizer afterwards is the usual order, so
    this call does not warn without one). Returns ``model`` (or the new layer if ``model``
    itself is a matching layer); call :func:`set_rank` instead of passing ``rank`` for the
    :class:`~drift_policy.Replacement` records.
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
        found = _require_layers(result, "modulate")
        _resplit(
            found, lambda layer: layer.set_rank(value), optimizer, moments, "modulate", warn=False
        )
    return result


def modulated_layers(model: nn.Module) -> list[tuple[str, RankModulated]]:
    """``(name, layer)`` for every rank-modulated layer, in module order."""
    return layers_of(model, RankModulated)


def _require_layers(model: nn.Module, caller: str) -> list[tuple[str, RankModulated]]:
    return require_layers(model, RankModulated, caller, "rank-modulated layer; call modulate first")


def _resplit(
    found: list[tuple[str, RankModulated]],
    operation: Callable[[RankModulated], Replacement | None],
    optimizer: OptimizerArg,
    moments: MomentPolicy,
    caller: str,
    warn: bool = True,
) -> list[Replacement]:
    """Apply ``operation`` to every layer, then rebind ``optimizer`` (checked beforehand, so
    that a bad optimizer changes nothing). With ``optimizer`` not given, replacing trainable
    tensors warns once per model (see the module doc)."""
    if optimizer_given(optimizer):
        tensors = [t for _, layer in found for t in layer.trainable_tensors().values()]
        check_optimizer(optimizer, moments, tensors)  # type: ignore[arg-type]
    changes = []
    for name, layer in found:
        change = operation(layer)
        if change is not None:
            change.name = name
            changes.append(change)
    layers = [layer for _, layer in found]
    rebind_or_warn(optimizer, changes, moments, caller, layers, warn, stacklevel=3)
    return changes


def max_rank(model: nn.Module) -> int:
    """The largest full rank min(m, n) over the model's rank-modulated layers."""
    return max(layer.max_rank for _, layer in _require_layers(model, "max_rank"))


def ranks(model: nn.Module) -> dict[str, tuple[int, int]]:
    """``{name: (current rank, maximum rank)}`` of every rank-modulated layer."""
    return {n: (m.current_rank, m.max_rank) for n, m in _require_layers(model, "ranks")}


def set_rank(
    model: nn.Module,
    rank: int | Mapping[str, int],
    optimizer: OptimizerArg = NOT_GIVEN,
    moments: MomentPolicy = "project",
    force: bool = False,
) -> list[Replacement]:
    """Set every rank-modulated layer to ``min(rank, its maximum)``, up or down; or, with a
    mapping ``{layer name: rank}`` (as :mod:`drift_policy.rank_policies` computes them), each
    named layer to its own rank, leaving the others as they are.

    Each layer whose rank changes is re-split from its current effective weight (``force``
    re-splits factored layers at an unchanged rank too). With ``optimizer`` the optimizer is
    rebound afterwards (:func:`drift_policy.rebind_optimizer`, with ``moments``);
    ``optimizer=None`` says none holds the model's parameters. Left out, replacing trainable
    tensors emits a :class:`~drift_policy.DriftPolicyWarning` once per model: an optimizer
    built earlier would keep the old tensors and never train the new ones.
    Returns the re-split layers' :class:`~drift_policy.Replacement` records.
    """
    found = _require_layers(model, "set_rank")
    targets = resolve_ranks(found, rank, "set_rank")
    chosen = [(name, layer) for name, layer in found if name in targets]
    by_layer = {id(layer): targets[name] for name, layer in chosen}
    return _resplit(
        chosen,
        lambda layer: layer.set_rank(by_layer[id(layer)], force=force),
        optimizer,
        moments,
        "set_rank",
    )


def reorthonormalize(
    model: nn.Module,
    optimizer: OptimizerArg = NOT_GIVEN,
    moments: MomentPolicy = "project",
) -> list[Replacement]:
    """Re-orthonormalise every factored layer's ``u`` and ``vh`` by QR, keeping the weights
    (the paper's appendix variant, meant to run after each optimizer step; it is slower and
    the paper saw no gain). The optimizer is rebound like after a rank change."""
    found = _require_layers(model, "reorthonormalize")
    return _resplit(found, RankModulated.reorthonormalize, optimizer, moments, "reorthonormalize")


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
    """Force every rank-modulated layer to one training path (``"auto"`` restores the rule's
    choice); for tests and benchmarks, not part of the top-level API."""
    if path not in PATH_CHOICES:
        raise ValueError(f"set_compute_path: path must be one of {PATH_CHOICES}, got {path!r}")
    for _, layer in _require_layers(model, "set_compute_path"):
        layer.path = path
