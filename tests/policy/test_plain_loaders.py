"""An adapted model's state dict, loaded by a model that knows nothing of drift_policy (the
plain network, a framework's ``from_pretrained``), gives the function the adapted model
computes, or fails loudly; never the plain model's own initial weights."""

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


def _network(name: str, dtype=torch.float64):
    if name == "ours":
        inputs = unet_inputs(dtype=dtype)
        return (lambda seed: make_unet(dtype=dtype, seed=seed)), (lambda m: m(*inputs))
    x, t = diffusers_inputs(dtype=dtype)
    return (lambda seed: make_diffusers_unet(dtype=dtype, seed=seed)), (lambda m: m(x, t).sample)


def _adapt(model: nn.Module, adapter: str, run) -> nn.Module:
    """Adapt ``model`` and train it a few steps, so no adapter part is at its initial value."""
    if adapter == "lora":
        dp.inject_lora(model, rank=3, alpha=2.0)
    else:
        dp.modulate(model, rank=None if adapter == "full" else int(adapter))
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    optimize(opt, lambda: run(model).square().mean(), 3)
    return model


@pytest.mark.parametrize("network", ["ours", "diffusers"])
@pytest.mark.parametrize("adapter", ["1", "7", "full", "lora"])
def test_a_plain_model_loading_non_strictly_computes_the_adapted_function(network, adapter):
    build, run = _network(network)
    model = build(0)
    _adapt(model, adapter, run)
    with torch.no_grad():
        expected = run(model)
    plain = build(5)  # other initial weights
    result = plain.load_state_dict(save_load(model.state_dict()), strict=False)
    assert not result.missing_keys  # every plain weight is in the state dict
    assert result.unexpected_keys  # the parts (and the ranks) are reported
    with torch.no_grad():
        assert rel_err(run(plain), expected) < 1e-12
    with pytest.raises(RuntimeError, match="Unexpected key"):
        build(5).load_state_dict(model.state_dict(), strict=True)


@pytest.mark.parametrize("adapter", ["4", "lora"])
def test_the_adapted_model_restores_its_parts_exactly(adapter):
    build, run = _network("ours")
    model = build(0)
    _adapt(model, adapter, run)
    state = save_load(model.state_dict())
    fresh = build(3)
    if adapter == "lora":
        dp.inject_lora(fresh, rank=3, alpha=2.0)
    else:
        dp.modulate(fresh, rank=9)
    result = fresh.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    own = model.state_dict()
    for key, value in fresh.state_dict().items():
        assert torch.equal(value, own[key]), key  # the parts bit for bit, not re-split


@pytest.mark.parametrize("adapter", ["4", "lora"])
def test_a_weight_edited_after_saving_is_refused(adapter):
    build, run = _network("ours")
    model = build(0)
    _adapt(model, adapter, run)
    state = model.state_dict()
    key = "mid.0.conv1.0.weight"
    state[key] = state[key] * 0.5
    fresh = build(3)
    if adapter == "lora":
        dp.inject_lora(fresh, rank=3, alpha=2.0)
    else:
        dp.modulate(fresh, rank=4)
    with pytest.raises(RuntimeError, match=r"mid\.0\.conv1\.0\.weight disagrees with the parts"):
        fresh.load_state_dict(state)
    del state[key]  # as the message says: without the weight entry, the parts load
    fresh.load_state_dict(state, strict=False)
    with torch.no_grad():
        assert rel_err(run(fresh), run(model)) < 1e-12


@pytest.mark.parametrize("rank", [2, 16, None])
def test_diffusers_save_pretrained_then_a_plain_from_pretrained(tmp_path, rank):
    """diffusers' own save and load (safetensors, no drift_policy on the loading side) of a
    modulated UNet1DModel give back the function it computes (float32, 1e-5 relative)."""
    from diffusers import UNet1DModel

    build, run = _network("diffusers", dtype=torch.float32)
    model = build(0)
    _adapt(model, "full" if rank is None else str(rank), run)
    with torch.no_grad():
        expected = run(model)
    model.save_pretrained(tmp_path)
    loaded = UNet1DModel.from_pretrained(tmp_path)
    assert not any(isinstance(m, dp.RankModulated) for m in loaded.modules())
    with torch.no_grad():
        assert rel_err(run(loaded), expected) < 1e-5
