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
    model = make_unet()
    dp.inject_lora(model, rank=4)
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
    (change,) = dp.inject_lora(nn.Sequential(nn.Conv1d(3, 5, 3).double()), rank=2, alpha=3.0)
    layer = change.layer
    with torch.no_grad():
        layer.up.fill_(0.1)
    x = torch.randn(2, 3, 7, dtype=torch.float64)
    base = nn.functional.conv1d(x, layer.base_weight.view(5, 3, 3), layer.bias)
    update = nn.functional.conv1d(
        x, (0.1 * torch.ones(5, 2, dtype=torch.float64) @ layer.down).view(5, 3, 3)
    )
    assert rel_err(layer(x), base + 3.0 * update) < 1e-13


def test_merge_and_reinject_preserve_outputs_and_reset_optimizer_state():
    model = make_unet()
    dp.inject_lora(model, rank=6)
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
    dp.merge_lora(model)
    assert not dp.lora_layers(model)
    with torch.no_grad():
        assert rel_err(model(*inputs), y) < 1e-13


def test_lora_checkpoint_round_trip_across_ranks():
    model = make_unet()
    dp.inject_lora(model, rank=5)
    with torch.no_grad():
        for _, layer in dp.lora_layers(model):
            layer.up.normal_()
    fresh = make_unet(seed=2)
    dp.inject_lora(fresh, rank=2)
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


def test_inject_and_merge_rebind_the_optimizer_as_set_rank_does():
    """D(L)'s switch: the plain weights leave the optimizer and the adapters take their place
    with fresh state (the biases keep theirs); merging puts plain weights back, fresh."""
    model = make_unet()
    inputs = unet_inputs()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    optimize(opt, lambda: model(*inputs).square().mean(), 2)
    convs = [m for m in model.modules() if isinstance(m, nn.Conv1d)]
    biases = {id(m.bias): opt.state[m.bias]["exp_avg"].clone() for m in convs}
    with torch.no_grad():
        y = model(*inputs)

    changes = dp.inject_lora(model, 4, optimizer=opt)

    with torch.no_grad():
        assert rel_err(model(*inputs), y) < 1e-13
    layers = dict(dp.lora_layers(model))
    assert {c.name for c in changes} == set(layers) and len(changes) == len(layers)
    for change in changes:
        assert change.layer is layers[change.name]
        assert set(change.old) == {"weight"} and set(change.new) == {"up", "down"}
        assert change.rank_change is None
    trainable = [p for p in model.parameters() if p.requires_grad]
    assert len(opt.param_groups) == 1
    assert [id(p) for p in opt.param_groups[0]["params"]] == [id(p) for p in trainable]
    adapters = {id(t) for layer in layers.values() for t in (layer.up, layer.down)}
    assert not any(id(p) in adapters for p in opt.state)
    for layer in layers.values():  # the same bias Parameter, with its Adam state
        assert torch.equal(opt.state[layer.bias]["exp_avg"], biases[id(layer.bias)])
    optimize(opt, lambda: model(*inputs).square().mean(), 2)
    with torch.no_grad():
        y = model(*inputs)

    merged = dp.merge_lora(model, optimizer=opt)

    assert not dp.lora_layers(model) and len(merged) == len(layers)
    plain = dict(model.named_modules())
    for change in merged:
        assert change.layer is plain[change.name] and isinstance(change.layer, nn.Conv1d)
        assert set(change.old) == {"up", "down"} and change.new == {"weight": change.layer.weight}
        assert change.layer.weight not in opt.state
    assert [id(p) for p in opt.param_groups[0]["params"]] == [id(p) for p in model.parameters()]
    with torch.no_grad():
        assert rel_err(model(*inputs), y) < 1e-13
    optimize(opt, lambda: model(*inputs).square().mean(), 1)


def test_a_bad_optimizer_is_refused_before_anything_changes():
    model = make_unet()
    with pytest.raises(dp.DriftPolicyError, match="optimizer must be"):
        dp.inject_lora(model, 4, optimizer="adam")
    assert not dp.lora_layers(model)
    dp.inject_lora(model, 4)
    with pytest.raises(dp.DriftPolicyError, match="optimizer must be"):
        dp.merge_lora(model, optimizer=[])
    with pytest.raises(dp.DriftPolicyError, match="optimizer must be"):
        dp.set_lora_rank(model, 2, optimizer=[])
    assert all(layer.current_rank == min(4, layer.max_rank) for _, layer in dp.lora_layers(model))


def test_lora_changes_have_no_moments_to_project():
    model = make_unet()
    dp.inject_lora(model, 6)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    optimize(opt, lambda: model(*unet_inputs()).square().mean(), 1)
    changes = dp.set_lora_rank(model, 2, optimizer=None)
    with pytest.raises(dp.OptimizerStateError, match="moments='reset'"):
        dp.rebind_optimizer(opt, changes, moments="project")
    dp.rebind_optimizer(opt, changes, moments="reset")
    assert [id(p) for p in opt.param_groups[0]["params"]] == [
        id(p) for p in model.parameters() if p.requires_grad
    ]


def test_a_layer_as_the_model_is_replaced_by_the_records_layer():
    (change,) = dp.inject_lora(nn.Conv1d(3, 5, 3), 2)
    assert isinstance(change.layer, dp.LoRALayer) and change.name == "<root>"
    (merged,) = dp.merge_lora(change.layer)
    assert type(merged.layer) is nn.Conv1d
