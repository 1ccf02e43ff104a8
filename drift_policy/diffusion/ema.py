"""An exponential moving average of a model's weights that survives rank changes.

Rank modulation re-parameterises layers (new factors, new shapes) whenever the rank changes,
so averaging the factors themselves would mix incompatible bases. The average is kept in
weight space instead: ``averaged`` is a plain copy of the model (adapted layers replaced by
ordinary ones) and each update blends in the *effective* weight of every rank-modulated or LoRA
layer, and every other parameter as is. The decay follows Chi et al.'s warm-up,
``1 - (1 + step / inv_gamma) ** -power`` clipped to [min_decay, max_decay].
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from drift_policy.lora import lora_layers, merge_lora
from drift_policy.modulation.adapted import AdaptedLayer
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
        for name, module in model.named_modules():
            target = targets.get(name)
            if target is None:
                raise ValueError(f"EMA: module {name!r} has no counterpart in the averaged copy")
            if isinstance(module, AdaptedLayer):
                target.weight.lerp_(module.effective_weight().to(target.weight.dtype), weight)
                if module.bias is not None:
                    target.bias.lerp_(module.bias, weight)
                continue
            if isinstance(target, AdaptedLayer):
                raise ValueError(f"EMA: module {name!r} differs in kind from its copy")
            for key, param in module.named_parameters(recurse=False):
                getattr(target, key).lerp_(param, weight)
            for key, buffer in module.named_buffers(recurse=False):
                getattr(target, key).copy_(buffer)

    def state_dict(self) -> dict:
        return {"averaged": self.averaged.state_dict(), "step_count": self.step_count}

    def load_state_dict(self, state: dict) -> None:
        self.averaged.load_state_dict(state["averaged"])
        self.step_count = int(state["step_count"])
