"""The LoRA baseline of the paper's D(L) and D(LR) variants: low-rank adapters on a frozen base.

    y = W_base x + alpha * (up @ down) x + b

with the weight seen as a matrix exactly as rank modulation sees it (see
:mod:`drift_policy.adapted.spec`): ``down`` is r x n (for a Conv1d a k-tap convolution to r
channels), ``up`` is m x r (a 1x1 convolution). ``up`` starts at zero, so injecting adapters
leaves the network's outputs unchanged; ``down`` starts Kaiming-uniform as in the LoRA paper.
``alpha`` multiplies the update as in the DRIFT paper's formula (no division by r). The base
weight is frozen; the bias stays trainable by default (as under rank modulation), so the two
methods differ only in how the weight is trained.

Changing the rank means merging the adapters into the base and injecting fresh ones
(:func:`set_lora_rank`): the new adapters are freshly initialised, which is what the paper
blames for D(LR)'s instability. Rank modulation (:func:`drift_policy.modulate`) is the default
method of this package; LoRA exists to compare against.

:func:`inject_lora`, :func:`set_lora_rank` and :func:`merge_lora` follow the conventions of
:func:`drift_policy.set_rank` (see :mod:`drift_policy.modulation.modulate`): each takes
``optimizer=``, rebinds it through :func:`drift_policy.rebind_optimizer` (the replaced tensors
leave their param group, the new ones take their place, with fresh state: a new adapter or a
merged weight has no gradient history) and returns the :class:`~drift_policy.Replacement`
records of the changed layers. The model is changed in place; when ``model`` itself is the
only layer replaced, the record's ``layer`` is the module that replaces it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import torch
from torch import Tensor, nn

from drift_policy.adapted.functional import frozen_dense
from drift_policy.adapted.layer import AdaptedLayer, Replacement, check_rank
from drift_policy.adapted.select import layers_of, replace_modules, require_layers, select_targets
from drift_policy.adapted.spec import LayerSpec
from drift_policy.exceptions import InvalidRankError
from drift_policy.optim import NOT_GIVEN, OptimizerArg, check_optimizer
from drift_policy.optim.rebind import optimizer_given, rebind_or_warn
from drift_policy.rank_policies import resolve_ranks


class LoRALayer(AdaptedLayer):
    """A frozen Conv1d / ConvTranspose1d / Linear plus a trainable low-rank update.

    Its state dict holds ``base_weight``, ``up``, ``down``, ``bias``, ``rank`` and the merged
    weight as ``weight``, for plain loaders (see :class:`~drift_policy.adapted.AdaptedLayer`)."""

    own_weight_keys = ("base_weight", "up", "down")

    def __init__(
        self,
        base: nn.Module,
        rank: int,
        alpha: float = 1.0,
        train_bias: bool = True,
        name: str = "",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.spec = LayerSpec.from_layer(base, name)
        self.module_name = name
        where = f"module {name!r}"
        rank = check_rank(rank, where)
        if rank > self.spec.max_rank:
            raise InvalidRankError(
                f"{where}: LoRA rank {rank} is above the layer's {self.spec.max_rank}"
            )
        if not isinstance(alpha, (int, float)) or not math.isfinite(alpha):
            raise ValueError(f"{where}: alpha must be a finite number, got {alpha!r}")
        self.alpha = float(alpha)
        weight = base.weight.detach()
        self.register_buffer("base_weight", weight.reshape(self.spec.matrix_shape).clone())
        bias = base.bias
        if bias is not None:
            bias.requires_grad_(train_bias)
        self.register_parameter("bias", bias)
        self.register_buffer("rank", torch.tensor(rank, dtype=torch.int64))
        self._new_adapters(rank, generator)

    def _new_adapters(self, rank: int, generator: torch.Generator | None = None) -> None:
        m, n = self.spec.matrix_shape
        like = self._like()
        down = torch.empty(rank, n, **like)
        # Kaiming-uniform with a = sqrt(5), as nn.Linear and LoRA initialise their down factor.
        bound = 1.0 / math.sqrt(n)
        down.uniform_(-bound, bound, generator=generator)
        bias = self._parameters.pop("bias", None)
        self._parameters.pop("up", None)
        self._parameters.pop("down", None)
        self.register_parameter("up", nn.Parameter(torch.zeros(m, rank, **like)))
        self.register_parameter("down", nn.Parameter(down.contiguous()))
        self.register_parameter("bias", bias)
        self.rank.fill_(rank)

    def _like(self) -> dict[str, torch.dtype | torch.device]:
        """The dtype and device of the layer's weights (the adapters are made like them)."""
        return {"dtype": self.base_weight.dtype, "device": self.base_weight.device}

    def base_matrix(self) -> Tensor:
        """The frozen base weight as an m x n matrix (here the buffer itself; a subclass that
        stores it otherwise, such as :class:`drift_policy.qlora.QLoRALayer`, computes it)."""
        return self.base_weight

    def trainable_tensors(self) -> dict[str, nn.Parameter]:
        return {"up": self.up, "down": self.down}

    def effective_weight(self) -> Tensor:
        """``W_base + alpha * up @ down``, shaped like the plain layer's weight."""
        return self._compose(self.base_matrix(), self.up, self.down)

    def _compose(self, base: Tensor, up: Tensor, down: Tensor) -> Tensor:
        return torch.addmm(base, up, down, alpha=self.alpha).view(self.spec.weight_shape)

    def weight_terms(self) -> tuple[Tensor, Tensor, Tensor, float]:
        """``(base_weight, up, down, alpha)``: the effective weight without recomposing."""
        return self.base_matrix(), self.up, self.down, self.alpha

    def merge(self) -> None:
        """Fold the adapters into the base weight and zero ``up`` (outputs unchanged)."""
        with torch.no_grad():
            self.base_weight.addmm_(self.up, self.down, alpha=self.alpha)
            self.up.zero_()

    def _load_from_state_dict(  # type: ignore[no-untyped-def]
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
    ):
        """Resize the adapters to the checkpoint's rank before loading."""
        self._take_saved_weight(state_dict, prefix, errors)
        key = prefix + "rank"
        if key in state_dict and int(state_dict[key]) != self.current_rank:
            self._new_adapters(int(state_dict[key]))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
        )

    def _recompose(self, parts: dict[str, Tensor]) -> Tensor | None:
        base, up, down = (parts[k] for k in self.own_weight_keys)
        m, n = self.matrix_shape
        r = up.shape[-1] if up.dim() == 2 else -1
        if (tuple(base.shape), tuple(up.shape), tuple(down.shape)) != ((m, n), (m, r), (r, n)):
            return None
        return self._compose(base, up, down)

    def forward(self, x: Tensor, output_size: list[int] | None = None) -> Tensor:
        if output_size is not None:
            raise TypeError(f"module {self.module_name!r}: LoRALayer takes no output_size")
        base = self.base_matrix().view(self.spec.weight_shape)
        y = frozen_dense(self.spec, x, base, self.bias, None)
        return y + self.spec.factorised(x, self.up * self.alpha, self.down)

    def to_plain(self) -> nn.Module:
        """An ordinary layer with the merged weight and the same bias Parameter."""
        with torch.no_grad():
            weight = nn.Parameter(self.effective_weight().detach().clone())
        return self.spec.build(weight, self.bias, self.training)

    def extra_repr(self) -> str:
        m, n = self.matrix_shape
        return (
            f"{self.spec.describe()}, matrix={m}x{n}, rank={self.current_rank}, alpha={self.alpha}"
        )


def lora_layers(model: nn.Module) -> list[tuple[str, LoRALayer]]:
    """``(name, layer)`` for every LoRA layer of ``model``."""
    return layers_of(model, LoRALayer)


def _check(optimizer: OptimizerArg) -> None:
    """Refuse a bad ``optimizer=`` before anything changes."""
    if optimizer_given(optimizer):
        check_optimizer(optimizer, "reset")


def inject_lora(
    model: nn.Module,
    rank: int | Mapping[str, int],
    alpha: float = 1.0,
    layers: Sequence[type[nn.Module]] = (nn.Conv1d,),
    exclude: Sequence[str] = (),
    train_bias: bool = True,
    generator: torch.Generator | None = None,
    optimizer: OptimizerArg = NOT_GIVEN,
) -> list[Replacement]:
    """Freeze every matching layer and give it a LoRA adapter of ``min(rank, its maximum)``
    (or, with a mapping ``{layer name: rank}``, of its own rank; every matching layer must be
    named), in place. Same selection rules as :func:`drift_policy.modulate`; outputs are
    unchanged.

    With ``optimizer``, each adapted layer's plain weight leaves it and the layer's ``up`` and
    ``down`` take its place in its param group, with fresh state (the bias stays, with its
    state): what the paper's D(L) does at the switch to online adaptation. Injecting before
    the optimizer is built is the usual order, so leaving ``optimizer`` out does not warn.
    Returns one :class:`~drift_policy.Replacement` per adapted layer (``{"weight"}`` replaced
    by ``{"up", "down"}``).
    """
    return inject_adapters(
        model,
        rank,
        lambda layer, r, name: LoRALayer(layer, r, alpha, train_bias, name, generator),
        layers,
        exclude,
        optimizer,
        "inject_lora",
    )


def inject_adapters(
    model: nn.Module,
    rank: int | Mapping[str, int],
    make: Callable[[nn.Module, int, str], LoRALayer],
    layers: Sequence[type[nn.Module]],
    exclude: Sequence[str],
    optimizer: OptimizerArg,
    caller: str,
) -> list[Replacement]:
    """:func:`inject_lora` with the adapter layer built by ``make(plain layer, rank, name)``
    (a :class:`LoRALayer` or a subclass, such as :class:`drift_policy.qlora.QLoRALayer`)."""
    targets = select_targets(model, layers, exclude, caller=caller)
    specs = [(n, LayerSpec.from_layer(m, n)) for n, m in targets.values()]
    wanted = resolve_ranks(specs, rank, caller)  # type: ignore[arg-type]
    missing = [n for n, _ in specs if n not in wanted]
    if missing:
        raise InvalidRankError(f"{caller}: the rank mapping names no rank for {missing[0]!r}")
    _check(optimizer)
    weights = {key: m.weight for key, (_, m) in targets.items()}
    wrapped = {key: make(m, wanted[n], n) for key, (n, m) in targets.items()}
    replace_modules(model, dict(wrapped))
    changes = [
        Replacement(
            layer,
            layer.module_name,
            layer.max_rank,
            layer.current_rank,
            {"weight": weights[key]},
            layer.trainable_tensors(),
        )
        for key, layer in wrapped.items()
    ]
    rebind_or_warn(optimizer, changes, "reset", caller, [], warn=False, stacklevel=3)
    return changes


def _require(model: nn.Module, caller: str) -> list[tuple[str, LoRALayer]]:
    return require_layers(model, LoRALayer, caller, "LoRA layer")


def merge_lora(model: nn.Module, optimizer: OptimizerArg = NOT_GIVEN) -> list[Replacement]:
    """Replace every LoRA layer by an ordinary layer with the merged weight (in place).

    With ``optimizer``, each layer's ``up`` and ``down`` leave it and the merged plain weight
    (trainable again) takes their place, with fresh state. Merging is usually the end of
    training, so leaving ``optimizer`` out does not warn. Returns one
    :class:`~drift_policy.Replacement` per merged layer (``{"up", "down"}`` replaced by
    ``{"weight"}``; its ``layer`` is the new plain layer).
    """
    found = _require(model, "merge_lora")
    _check(optimizer)
    plain = {id(layer): layer.to_plain() for _, layer in found}
    replace_modules(model, plain)
    changes = [
        Replacement(
            plain[id(layer)],
            name,
            layer.current_rank,
            layer.max_rank,
            layer.trainable_tensors(),
            {"weight": plain[id(layer)].weight},
        )
        for name, layer in found
    ]
    rebind_or_warn(optimizer, changes, "reset", "merge_lora", [], warn=False, stacklevel=2)
    return changes


def set_lora_rank(
    model: nn.Module,
    rank: int | Mapping[str, int],
    optimizer: OptimizerArg = NOT_GIVEN,
    generator: torch.Generator | None = None,
) -> list[Replacement]:
    """Merge the adapter of every layer whose rank ``min(rank, its maximum)`` differs from its
    current one into its base and inject a fresh one at that rank; a layer whose clipped rank
    is unchanged keeps its adapter and optimizer state, as :func:`drift_policy.set_rank`
    re-splits only the layers whose rank changes. A mapping ``{layer name: rank}`` sets each
    named layer to its own rank and leaves the others as they are.

    The output is unchanged (the fresh ``up`` is zero). With ``optimizer`` the new adapters
    replace the old ones in their param groups with fresh (reset) state: a fresh adapter has
    no gradient history. ``optimizer=None`` says none holds the model's parameters; left out,
    re-injecting trainable adapters warns once per model, as :func:`drift_policy.set_rank`
    does. Returns the re-injected layers' :class:`~drift_policy.Replacement` records.
    """
    found = _require(model, "set_lora_rank")
    targets = resolve_ranks(found, rank, "set_lora_rank")
    _check(optimizer)
    changes = []
    for name, layer in found:
        if name not in targets or targets[name] == layer.current_rank:
            continue
        old = layer.trainable_tensors()
        old_rank = layer.current_rank
        layer.merge()
        layer._new_adapters(targets[name], generator)
        changes.append(
            Replacement(layer, name, old_rank, layer.current_rank, old, layer.trainable_tensors())
        )
    layers = [layer for _, layer in found]
    rebind_or_warn(optimizer, changes, "reset", "set_lora_rank", layers, warn=True, stacklevel=2)
    return changes
