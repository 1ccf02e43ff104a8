"""An exponential moving average of a model's weights that survives rank changes.

Rank modulation re-parameterises layers (new factors, new shapes) whenever the rank changes,
so averaging the factors themselves would mix incompatible bases. The average is kept in
weight space instead: ``averaged`` is a plain copy of the model (adapted layers replaced by
ordinary ones), and each update blends in the *effective* weight ``W = B + L R`` of every
rank-modulated or LoRA layer (B the frozen part or base, L R the low-rank part), and every other
parameter as is. The decay follows Chi et al.'s warm-up,
``1 - (1 + step / inv_gamma) ** -power`` clipped to [min_decay, max_decay].

The update is exact in weight space without recomposing W: with ``w = 1 - decay``,

    E <- (1 - w) E + w W = lerp(E, B, w) + w L R,

one blend with the frozen part (the same pass a plain layer's blend makes) and one in-place
low-rank product accumulated into E (``E.addmm_``, m n r multiply-adds and no m x n temporary),
where recomposing would build W (m n r and an m x n tensor) and then blend. All plain blends
(other parameters, biases, dense weights and the frozen parts) run as one ``torch._foreach_lerp_``.
``tests/policy/test_ema.py`` checks it against the recomposing update across rank changes.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from drift_policy.adapted.layer import AdaptedLayer
from drift_policy.lora import lora_layers, merge_lora
from drift_policy.modulation.modulate import demodulate, modulated_layers


def plain_copy(model: nn.Module) -> nn.Module:
    """A deep copy of ``model`` with every adapted layer replaced by an ordinary one."""
    clone = copy.deepcopy(model)
    if modulated_layers(clone):
        clone = demodulate(clone)
    if lora_layers(clone):
        clone = merge_lora(clone)
    return clone


class EMA:
    """Weight-space EMA. ``update(model)`` after each optimizer step; use ``averaged``."""

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        inv_gamma: float = 1.0,
        min_decay: float = 0.0,
        max_decay: float = 0.9999,
        update_after_step: int = 0,
    ) -> None:
        if not 0.0 <= min_decay <= max_decay < 1.0:
            raise ValueError(
                f"EMA: need 0 <= min_decay <= max_decay < 1, got {min_decay}, {max_decay}"
            )
        if power <= 0 or inv_gamma <= 0:
            raise ValueError(f"EMA: power and inv_gamma must be > 0, got {power}, {inv_gamma}")
        self.power, self.inv_gamma = power, inv_gamma
        self.min_decay, self.max_decay = min_decay, max_decay
        self.update_after_step = update_after_step
        self.averaged = plain_copy(model)
        self.averaged.requires_grad_(False)
        self.averaged.eval()
        self.step_count = 0

    def decay(self) -> float:
        """The decay the next update uses (0 for the first updates: a plain copy)."""
        step = max(0, self.step_count - self.update_after_step - 1)
        if step <= 0:
            return 0.0
        value = 1.0 - (1.0 + step / self.inv_gamma) ** -self.power
        return min(max(value, self.min_decay), self.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Blend ``model``'s current (effective) weights into ``averaged``."""
        weight = 1.0 - self.decay()
        self.step_count += 1
        targets = dict(self.averaged.named_modules())
        blend_to: list[Tensor] = []
        blend_from: list[Tensor] = []
        products: list[tuple[Tensor, Tensor, Tensor, float]] = []
        copy_to: list[Tensor] = []
        copy_from: list[Tensor] = []
        for name, module in model.named_modules():
            target = targets.get(name)
            if target is None:
                raise ValueError(f"EMA: module {name!r} has no counterpart in the averaged copy")
            if isinstance(module, AdaptedLayer):
                if isinstance(target, AdaptedLayer):
                    raise ValueError(f"EMA: module {name!r} differs in kind from its copy")
                terms = module.weight_terms()
                if terms is None:
                    blend_to.append(target.weight)
                    blend_from.append(module.weight)
                else:
                    base, left, right, scale = terms
                    matrix = target.weight.view(base.shape)
                    blend_to.append(matrix)
                    blend_from.append(base)
                    products.append((matrix, left, right, scale))
                if module.bias is not None:
                    blend_to.append(target.bias)
                    blend_from.append(module.bias)
                continue
            if isinstance(target, AdaptedLayer):
                raise ValueError(f"EMA: module {name!r} differs in kind from its copy")
            for key, param in module._parameters.items():
                if param is not None:
                    blend_to.append(target._parameters[key])
                    blend_from.append(param)
            for key, buffer in module._buffers.items():
                if buffer is not None:
                    copy_to.append(target._buffers[key])
                    copy_from.append(buffer)
        if blend_to:
            torch._foreach_lerp_(blend_to, blend_from, weight)
        for matrix, left, right, scale in products:
            matrix.addmm_(left, right, alpha=weight * scale)
        if copy_to:
            torch._foreach_copy_(copy_to, copy_from)

    def state_dict(self) -> dict:
        return {"averaged": self.averaged.state_dict(), "step_count": self.step_count}

    def load_state_dict(self, state: dict) -> None:
        self.averaged.load_state_dict(state["averaged"])
        self.step_count = int(state["step_count"])
