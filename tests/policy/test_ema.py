"""The weight-space EMA updates at the cost of the factors and equals the recomposing EMA."""

from __future__ import annotations

import copy

import pytest
import torch
from policy_helpers import make_unet, optimize, rel_err, unet_inputs
from torch import nn

import drift_policy as dp
from drift_policy.diffusion import EMA


class RecomposingEMA:
    """The EMA as written before: recompose every effective weight, then blend."""

    def __init__(self, model, **kwargs):
        self.ema = EMA(model, **kwargs)

    @torch.no_grad()
    def update(self, model):
        weight = 1.0 - self.ema.decay()
        self.ema.step_count += 1
        targets = dict(self.ema.averaged.named_modules())
        for name, module in model.named_modules():
            target = targets[name]
            if isinstance(module, (dp.RankModulated, dp.LoRALayer)):
                target.weight.lerp_(module.effective_weight().detach(), weight)
                if module.bias is not None:
                    target.bias.lerp_(module.bias, weight)
                continue
            for key, param in module.named_parameters(recurse=False):
                getattr(target, key).lerp_(param, weight)
            for key, buffer in module.named_buffers(recurse=False):
                getattr(target, key).copy_(buffer)


def _step_and_update(model, opt, inputs, emas):
    optimize(opt, lambda: model(*inputs).square().mean(), 1)
    for ema in emas:
        ema.update(model)


@pytest.mark.parametrize("adapter", ["modulation", "lora", "none"])
def test_ema_equals_the_recomposing_ema_across_rank_changes(adapter):
    model = make_unet((16, 32, 64))  # float64: the two orders of operations agree to ~1e-15
    layers = (nn.Conv1d, nn.ConvTranspose1d)
    if adapter == "modulation":
        dp.modulate(model, layers=layers)
    elif adapter == "lora":
        dp.inject_lora(model, rank=4, alpha=2.0, layers=layers)
    inputs = unet_inputs()
    ours = EMA(model, power=0.75)
    reference = RecomposingEMA(model, power=0.75)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    schedule = [None, 40, 40, 12, 12, 3, 64, 20, 20, 20]  # down, up, full rank, down again
    for rank in schedule:
        if rank is not None and adapter == "modulation":
            dp.set_rank(model, rank, optimizer=opt)
        elif rank is not None and adapter == "lora":
            dp.set_lora_rank(model, max(1, rank // 8), optimizer=opt)
        _step_and_update(model, opt, inputs, (ours, reference))
    assert 0.5 < ours.decay() < 1  # the averages really blend, not copy
    a = dict(ours.averaged.named_parameters())
    b = dict(reference.ema.averaged.named_parameters())
    assert a.keys() == b.keys()
    for name in a:
        assert rel_err(a[name], b[name]) < 1e-12, name
    current = (
        {n: p for n, p in dp.demodulate(copy.deepcopy(model)).named_parameters()}
        if (adapter == "modulation")
        else None
    )
    if current is not None:  # and it is an average, not the current weights
        assert max(rel_err(a[n], current[n]) for n in a) > 1e-3


def test_ema_update_makes_no_weight_sized_temporaries():
    """The update works at the cost of the factors: no m x n tensor is allocated per factored
    layer (the recomposing update allocated one per layer and step)."""
    model = dp.modulate(make_unet((32, 64, 128), dtype=torch.float32), rank=8)
    ema = EMA(model)
    ema.update(model)
    sizes = []

    from torch.utils._python_dispatch import TorchDispatchMode

    class Allocations(TorchDispatchMode):
        """Records the size of every tensor an op returns in new memory (views excluded)."""

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            flat = torch.utils._pytree.tree_leaves((args, kwargs))
            seen = {t.untyped_storage().data_ptr() for t in flat if isinstance(t, torch.Tensor)}
            for t in torch.utils._pytree.tree_leaves(out):
                if isinstance(t, torch.Tensor) and t.untyped_storage().data_ptr() not in seen:
                    sizes.append(t.numel())
            return out

    with Allocations():
        ema.update(model)
    largest = max((layer.matrix_shape[0] * layer.matrix_shape[1]) for _, layer in
                  dp.modulated_layers(model))  # fmt: skip
    factors = max(layer.u.numel() for _, layer in dp.modulated_layers(model) if not layer.is_dense)
    assert sizes and max(sizes) <= factors < largest
