"""An exponential moving average of a model's weights that stays exact across rank changes.

    ema = EMA(model)            # model plain, rank-modulated or with LoRA adapters
    for batch in data:
        loss(model, batch).backward()
        optimizer.step()
        ema.update(model)       # after every optimizer step, whatever the ranks are now
        ...
        drift_policy.set_rank(model, 32, optimizer=optimizer)   # any time
    evaluate(ema.averaged)      # ordinary layers holding the averaged weights

A parameter-list EMA (diffusers' ``EMAModel``) pairs its copies with ``model.parameters()`` by
position, so the first rank change, which replaces a layer's weight by new factors of other
shapes, breaks it. Averaging the factors themselves would mix
incompatible bases too. This EMA averages in weight space instead: ``averaged`` is a copy of
the model whose adapted layers are ordinary ones (:func:`plain_copy`), and each update blends
in the *effective* weight of every adapted layer, ``W = B + scale * L R`` (B the frozen part
or base, L R the trainable low-rank part, from the layer's ``weight_terms()``), and every other
parameter as it is; buffers are copied. The averaged weights are therefore the average of the
effective dense weights the model has had, whatever its ranks were at each step.

The update costs what the factors cost: with ``w = 1 - decay``,

    E <- (1 - w) E + w W = lerp(E, B, w) + w scale L R,

one blend with the frozen part (the pass a plain layer's blend makes) and one low-rank product
accumulated in place (``addmm_``: m n r multiply-adds, no m x n temporary), where recomposing W
first would build an m x n tensor per layer and step. All plain blends (other parameters,
biases, dense weights, frozen parts) run as one ``torch._foreach_lerp_``.

The decay follows Chi et al.'s warm-up, ``1 - (1 + step / inv_gamma) ** -power``, clipped to
[min_decay, max_decay] (0 for the first update: a plain copy).

Only the adapted layers' public interface is used (:class:`~drift_policy.adapted.AdaptedLayer`:
``weight_terms``, ``effective_weight``, ``bias``, ``to_plain``), so the EMA works for rank
modulation and LoRA alike and knows neither.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import Tensor, nn

from drift_policy.adapted import AdaptedLayer, replace_modules

__all__ = ["EMA", "plain_copy"]


def plain_copy(model: nn.Module) -> nn.Module:
    """A deep copy of ``model`` with every adapted layer (rank-modulated or LoRA) replaced by an
    ordinary layer holding its effective weight; ``model`` itself is untouched."""
    if not isinstance(model, nn.Module):
        raise TypeError(f"plain_copy: model must be an nn.Module, got {type(model).__name__}")
    clone = copy.deepcopy(model)
    adapted = [m for m in clone.modules() if isinstance(m, AdaptedLayer)]
    if not adapted:
        return clone
    return replace_modules(clone, {id(layer): layer.to_plain() for layer in adapted})


class EMA:
    """Weight-space EMA of ``model`` (see the module docstring).

    Call :meth:`update` after each optimizer step and evaluate with :attr:`averaged` (always
    in eval mode, no gradients). The model may change ranks, gain or lose adapters between
    updates, as long as its module names stay those of the model the EMA was built from.

    Args:
        model: the model to average (its current effective weights start the average).
        power, inv_gamma: the warm-up ``1 - (1 + step / inv_gamma) ** -power``.
        min_decay, max_decay: the clip of the decay, ``0 <= min_decay <= max_decay < 1``.
        update_after_step: updates before the warm-up starts (each a plain copy).
    """

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        inv_gamma: float = 1.0,
        min_decay: float = 0.0,
        max_decay: float = 0.9999,
        update_after_step: int = 0,
    ) -> None:
        if not isinstance(model, nn.Module):
            raise TypeError(f"EMA: model must be an nn.Module, got {type(model).__name__}")
        if not 0.0 <= min_decay <= max_decay < 1.0:
            raise ValueError(
                f"EMA: need 0 <= min_decay <= max_decay < 1, got {min_decay}, {max_decay}"
            )
        if power <= 0 or inv_gamma <= 0:
            raise ValueError(f"EMA: power and inv_gamma must be > 0, got {power}, {inv_gamma}")
        if isinstance(update_after_step, bool) or not isinstance(update_after_step, int):
            raise ValueError(f"EMA: update_after_step must be an int, got {update_after_step!r}")
        if update_after_step < 0:
            raise ValueError(f"EMA: update_after_step must be >= 0, got {update_after_step}")
        self.power, self.inv_gamma = power, inv_gamma
        self.min_decay, self.max_decay = min_decay, max_decay
        self.update_after_step = update_after_step
        self.averaged = plain_copy(model)
        self.averaged.requires_grad_(False)
        self.averaged.eval()
        self.step_count = 0
        # The averaged copy never changes structure: its modules by name, found once.
        self._targets = dict(self.averaged.named_modules())

    def decay(self) -> float:
        """The decay the next update uses (0 for the first updates: a plain copy)."""
        step = max(0, self.step_count - self.update_after_step - 1)
        if step <= 0:
            return 0.0
        value = 1.0 - (1.0 + step / self.inv_gamma) ** -self.power
        return min(max(value, self.min_decay), self.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Blend ``model``'s current effective weights into :attr:`averaged` and copy its
        buffers; ``model`` must have the module names of the model the EMA was built from."""
        blend_to, blend_from, products, copy_to, copy_from = self._pairs(model)
        weight = 1.0 - self.decay()
        self.step_count += 1
        if blend_to:
            torch._foreach_lerp_(blend_to, blend_from, weight)
        for matrix, left, right, scale in products:
            matrix.addmm_(left, right, alpha=weight * scale)
        if copy_to:
            torch._foreach_copy_(copy_to, copy_from)

    def _pairs(self, model: nn.Module) -> tuple[list, list, list, list, list]:
        """What one update blends, accumulates and copies, checked against the averaged
        copy before anything is written."""
        targets = self._targets
        blend_to: list[Tensor] = []
        blend_from: list[Tensor] = []
        products: list[tuple[Tensor, Tensor, Tensor, float]] = []
        copy_to: list[Tensor] = []
        copy_from: list[Tensor] = []
        for name, module in model.named_modules():
            target = targets.get(name)
            if target is None:
                raise ValueError(f"EMA: module {name!r} has no counterpart in the averaged copy")
            if isinstance(target, AdaptedLayer):  # plain_copy leaves none: a foreign copy
                raise ValueError(f"EMA: the averaged copy's module {name!r} is an adapted layer")
            if isinstance(module, AdaptedLayer):
                weight = target._parameters.get("weight")
                if weight is None or weight.numel() != _numel(module.matrix_shape):
                    raise ValueError(
                        f"EMA: module {name!r} ({module.matrix_shape[0]} x "
                        f"{module.matrix_shape[1]}) does not match its averaged counterpart"
                    )
                terms = module.weight_terms()
                if terms is None:
                    blend_to.append(weight)
                    blend_from.append(module.effective_weight())
                else:
                    base, left, right, scale = terms
                    matrix = weight.view(base.shape)
                    blend_to.append(matrix)
                    blend_from.append(base)
                    products.append((matrix, left, right, scale))
                if module.bias is not None:
                    blend_to.append(target._parameters["bias"])
                    blend_from.append(module.bias)
                continue
            for key, param in module._parameters.items():
                if param is not None:
                    blend_to.append(_counterpart(target._parameters, key, name, "parameter"))
                    blend_from.append(param)
            for key, buffer in module._buffers.items():
                if buffer is not None:
                    copy_to.append(_counterpart(target._buffers, key, name, "buffer"))
                    copy_from.append(buffer)
        return blend_to, blend_from, products, copy_to, copy_from

    def state_dict(self) -> dict[str, Any]:
        """The averaged weights and the update count (what :meth:`load_state_dict` takes)."""
        return {"averaged": self.averaged.state_dict(), "step_count": self.step_count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        missing = {"averaged", "step_count"} - set(state)
        if missing:
            raise KeyError(f"EMA.load_state_dict: the state lacks {sorted(missing)}")
        self.averaged.load_state_dict(state["averaged"])
        self.step_count = int(state["step_count"])


def _numel(shape: tuple[int, int]) -> int:
    return shape[0] * shape[1]


def _counterpart(tensors: dict[str, Any], key: str, module: str, kind: str) -> Tensor:
    found = tensors.get(key)
    if found is None:
        raise ValueError(
            f"EMA: {kind} {key!r} of module {module!r} has no counterpart in the averaged copy"
        )
    return found
