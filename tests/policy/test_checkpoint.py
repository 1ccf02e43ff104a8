"""State dicts restore modulated models, ranks included; demodulate gives deployable layers."""

from __future__ import annotations

import pytest
import torch
from policy_helpers import (
    diffusers_inputs,
    make_diffusers_unet,
    make_unet,
    optimize,
    rel_err,
    save_load,
    unet_inputs,
)
from torch import nn

import drift_policy as dp


@pytest.mark.parametrize("rank", [1, 7, 32, 64])
def test_round_trip_into_a_fresh_model_at_another_rank(rank):
    model = make_unet()
    dp.modulate(model, rank=rank)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    inputs = unet_inputs()
    optimize(opt, lambda: model(*inputs).square().mean(), 2)
    state = save_load(model.state_dict())
    assert all(state[f"{n}.rank"].item() == min(rank, m) for n, (_, m) in dp.ranks(model).items())
    fresh = make_unet(seed=3)  # other weights
    dp.modulate(fresh, rank=5)  # and another rank
    fresh.load_state_dict(state)
    assert dp.ranks(fresh) == dp.ranks(model)
    with torch.no_grad():
        assert (
            rel_err(fresh(*inputs), model(*inputs)) < 1e-13
        )  # separate allocations may differ in the last bit
    for (_, a), (_, b) in zip(dp.modulated_layers(model), dp.modulated_layers(fresh), strict=True):
        assert a.is_dense == b.is_dense
        assert {k for k, _ in a.named_parameters()} == {k for k, _ in b.named_parameters()}


def test_fresh_model_trains_on_after_restore():
    model = make_unet()
    dp.modulate(model, rank=9)
    fresh = dp.modulate(make_unet(seed=4))
    fresh.load_state_dict(model.state_dict())
    inputs = unet_inputs()
    fresh(*inputs).square().mean().backward()
    assert all(p.grad is not None for p in fresh.parameters())
    dp.set_rank(fresh, 3, optimizer=None)
    with torch.no_grad():
        assert rel_err(fresh(*inputs), model(*inputs)) < 1e-12


def test_bad_rank_in_checkpoint_is_reported():
    model = dp.modulate(make_unet(), rank=4)
    state = model.state_dict()
    state["down.1.0.conv1.0.rank"] = torch.tensor(10_000)
    with pytest.raises(RuntimeError, match="rank 10000 is outside"):
        dp.modulate(make_unet()).load_state_dict(state)


def test_diffusers_round_trip_and_demodulated_deployment():
    model = make_diffusers_unet()
    x, t = diffusers_inputs()
    dp.modulate(model, rank=6)
    with torch.no_grad():
        y = model(x, t).sample
    fresh = dp.modulate(make_diffusers_unet(seed=9))
    fresh.load_state_dict(save_load(model.state_dict()))
    with torch.no_grad():
        assert (
            rel_err(fresh(x, t).sample, y) < 1e-13
        )  # separate allocations may differ in the last bit
    plain = dp.demodulate(fresh)
    assert not any(isinstance(m, dp.RankModulated) for m in plain.modules())
    deployed = make_diffusers_unet(seed=11)
    deployed.load_state_dict(save_load(plain.state_dict()))  # a plain model, plain keys
    with torch.no_grad():
        assert rel_err(deployed(x, t).sample, y) < 1e-12


def test_module_to_dtype_keeps_rank_buffer_integer():
    layer = dp.modulate(nn.Conv1d(4, 8, 3), rank=2)
    layer.double()
    assert layer.rank.dtype == torch.int64 and layer.u.dtype == torch.float64
    assert layer.w_frozen.dtype == torch.float64


@pytest.mark.parametrize("rank", [None, 24, 7, 1])
@pytest.mark.parametrize("network", ["ours", "diffusers"])
def test_plain_checkpoint_loads_strictly_at_any_rank(rank, network):
    """Fine-tuning a pretrained plain policy with DRIFT: its state dict loads strictly into a
    modulated model at full rank (the weights), or below (loaded, then split at the current
    rank), and the model then computes what the plain model computes (float32, <= 1e-5)."""
    if network == "ours":
        build, inputs = make_unet, unet_inputs(dtype=torch.float32)
        kwargs = {"dtype": torch.float32}

        def run(m):
            return m(*inputs)
    else:
        build, (x, t) = make_diffusers_unet, diffusers_inputs(dtype=torch.float32)
        kwargs = {"dtype": torch.float32}

        def run(m):
            return m(x, t).sample

    pretrained = build(seed=7, **kwargs)
    state = save_load(pretrained.state_dict())
    model = dp.modulate(build(seed=1, **kwargs), rank=rank)
    ranks = dp.ranks(model)
    params = {id(p) for p in model.parameters()}
    result = model.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert dp.ranks(model) == ranks  # the current ranks are kept
    assert {id(p) for p in model.parameters()} == params  # an optimizer stays valid
    with torch.no_grad():
        assert rel_err(run(model), run(pretrained)) <= 1e-5
    # and it trains on from there
    run(model).square().mean().backward()
    for _, layer in dp.modulated_layers(model):
        assert all(p.grad is not None for p in layer.trainable_tensors().values())


def test_plain_checkpoint_with_a_wrong_shape_is_reported():
    state = make_unet(down_dims=(16, 32, 64)).state_dict()
    state["mid.0.conv1.0.weight"] = torch.zeros(64, 64, 3, dtype=torch.float64)
    model = dp.modulate(make_unet(down_dims=(16, 32, 64)), rank=4)
    with pytest.raises(RuntimeError, match=r"mid\.0\.conv1\.0\.weight.*shape"):
        model.load_state_dict(state)
    state["mid.0.conv1.0.weight"] = torch.full((64, 64, 5), float("nan"), dtype=torch.float64)
    with pytest.raises(RuntimeError, match="NaN"):
        model.load_state_dict(state)
