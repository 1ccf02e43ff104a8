"""The LoRA baseline: injection preserves outputs, only adapters (and biases) train, merge and
re-injection keep the function, fresh adapters get fresh optimizer state."""

from __future__ import annotations

import pytest
import torch
from policy_helpers import (
    diffusers_inputs,
    make_diffusers_unet,
    make_unet,
    optimize,
    rel_err,
    unet_inputs,
)
from torch import nn

import drift_policy as dp


def test_injection_preserves_outputs_and_up_starts_at_zero():
    model = make_unet()
    inputs = unet_inputs()
    with torch.no_grad():
        y0 = model(*inputs)
    dp.inject_lora(model, rank=4, alpha=2.0, layers=(nn.Conv1d, nn.ConvTranspose1d))
    layers = dp.lora_layers(model)
    assert layers and all(torch.count_nonzero(layer.up) == 0 for _, layer in layers)
    assert all(torch.count_nonzero(layer.down) > 0 for _, layer in layers)
    with torch.no_grad():
        assert rel_err(model(*inputs), y0) < 1e-14


def test_diffusers_injection_preserves_outputs():
    model = make_diffusers_unet()
    x, t = diffusers_inputs()
    with torch.no_grad():
        y0 = model(x, t).sample
    dp.inject_lora(model, rank=3, layers=(nn.Conv1d, nn.Linear))
    with torch.no_grad():
        assert rel_err(model(x, t).sample, y0) < 1e-14


def test_only_adapters_and_biases_train_and_base_stays_fixed():
    model = dp.inject_lora(make_unet(), rank=4)
    base = {n: layer.base_weight.clone() for n, layer in dp.lora_layers(model)}
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    inputs = unet_inputs()
    losses = optimize(opt, lambda: model(*inputs).square().mean(), 5)
    assert losses[-1] < losses[0]
    for name, layer in dp.lora_layers(model):
        assert torch.equal(layer.base_weight, base[name])
        assert layer.up.grad is not None and layer.up.grad.abs().max() > 0
        assert layer.down.grad is not None
        assert not layer.base_weight.requires_grad
    # The effective weight's change is exactly alpha * up @ down.
    name, layer = dp.lora_layers(model)[3]
    delta = layer.effective_weight().detach().reshape(layer.matrix_shape) - base[name]
    assert rel_err(delta, layer.alpha * layer.up.detach() @ layer.down.detach()) < 1e-12


def test_alpha_scales_the_update():
    torch.manual_seed(0)
    layer = dp.inject_lora(nn.Sequential(nn.Conv1d(3, 5, 3).double()), rank=2, alpha=3.0)[0]
    with torch.no_grad():
        layer.up.fill_(0.1)
    x = torch.randn(2, 3, 7, dtype=torch.float64)
    base = nn.functional.conv1d(x, layer.base_weight.view(5, 3, 3), layer.bias)
    update = nn.functional.conv1d(
        x, (0.1 * torch.ones(5, 2, dtype=torch.float64) @ layer.down).view(5, 3, 3)
    )
    assert rel_err(layer(x), base + 3.0 * update) < 1e-13


def test_merge_and_reinject_preserve_outputs_and_reset_optimizer_state():
    model = dp.inject_lora(make_unet(), rank=6)
    inputs = unet_inputs()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-2)
    optimize(opt, lambda: model(*inputs).square().mean(), 3)
    with torch.no_grad():
        y = model(*inputs)
    dp.set_lora_rank(model, 2, optimizer=opt, generator=torch.Generator().manual_seed(0))
    assert all(layer.current_rank == min(2, layer.max_rank) for _, layer in dp.lora_layers(model))
    with torch.no_grad():
        assert rel_err(model(*inputs), y) < 1e-13
    adapters = {id(t) for _, layer in dp.lora_layers(model) for t in (layer.up, layer.down)}
    assert len(opt.param_groups) == 1
    assert [id(p) for p in opt.param_groups[0]["params"]] == [
        id(p) for p in model.parameters() if p.requires_grad
    ]
    assert not any(id(p) in adapters for p in opt.state)  # fresh adapters: fresh state
    plain = dp.merge_lora(model)
    assert not dp.lora_layers(plain)
    with torch.no_grad():
        assert rel_err(plain(*inputs), y) < 1e-13


def test_lora_checkpoint_round_trip_across_ranks():
    model = dp.inject_lora(make_unet(), rank=5)
    with torch.no_grad():
        for _, layer in dp.lora_layers(model):
            layer.up.normal_()
    fresh = dp.inject_lora(make_unet(seed=2), rank=2)
    fresh.load_state_dict(model.state_dict())
    inputs = unet_inputs()
    with torch.no_grad():
        assert (
            rel_err(fresh(*inputs), model(*inputs)) < 1e-13
        )  # separate allocations may differ in the last bit


def test_lora_rank_errors():
    with pytest.raises(dp.InvalidRankError, match="above the largest layer rank 64"):
        dp.inject_lora(make_unet(), rank=65)
    with pytest.raises(dp.InvalidRankError, match="got 0"):
        dp.inject_lora(make_unet(), rank=0)
    with pytest.raises(dp.NoModulatedLayerError):
        dp.set_lora_rank(make_unet(), 3)
