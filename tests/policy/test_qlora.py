"""QLoRA: the frozen base is really stored in 4 bits (uint8 codes, two a byte) and close to
the plain weight, forward and backward train only the adapters, the EMA averages the effective
weights exactly, state dicts round-trip through weights-only checkpoints, and a merge
quantises the merged weight again. Needs torchao (the qlora extra)."""

from __future__ import annotations

import math

import pytest
import torch
from policy_helpers import conv_net, make_unet, optimize, save_load, unet_inputs
from torch import nn

import drift_policy as dp
from tests.optional import require_torchao


@pytest.fixture(autouse=True)
def _torchao() -> None:
    require_torchao()


def _qlora_unet(rank: int = 4) -> tuple[nn.Module, dict[str, torch.Tensor]]:
    """The test U-Net in float32 with QLoRA adapters, and each layer's plain weight before."""
    from drift_policy.qlora import inject_qlora

    model = make_unet(dtype=torch.float32)
    plain = {
        n: m.weight.detach().clone() for n, m in model.named_modules() if isinstance(m, nn.Conv1d)
    }
    inject_qlora(model, rank)
    return model, plain


def _inputs():
    return unet_inputs(dtype=torch.float32)


def test_the_base_is_stored_in_four_bits_close_to_the_plain_weight():
    from drift_policy.qlora import NF4_BLOCK, QLoRALayer

    model, plain = _qlora_unet()
    layers = dp.lora_layers(model)
    assert layers and all(isinstance(layer, QLoRALayer) for _, layer in layers)
    assert set(dict(layers)) == set(plain)
    stored = dense = 0
    for name, layer in layers:
        m, n = layer.matrix_shape
        padded = math.ceil(m * n / NF4_BLOCK) * NF4_BLOCK
        codes = layer.base_codes
        assert codes.dtype == torch.uint8 and codes.numel() == padded // 2, name  # 4 bits each
        assert layer.base_scales.dtype == torch.int8 and layer.base_scales.numel() == padded // 64
        # No buffer holds the weight in full precision: beside the codes and block scales,
        # one factor per group of 256 block scales, their mean and the 16 NF4 levels.
        buffers = dict(layer.named_buffers())
        assert set(buffers) == {"rank", "base_codes", "base_scales", "base_scale_factors",
                                "base_scale_mean", "base_levels"}  # fmt: skip
        assert buffers["base_levels"].numel() == 16
        assert buffers["base_scale_factors"].numel() == math.ceil(padded / 64 / 256)
        stored += layer.base_bytes()
        dense += m * n * plain[name].element_size()
        # NF4: every weight within half a level gap of its block's scale (the largest gap of
        # the 16 levels is 0.3038 of it); on average far closer.
        weight = plain[name].reshape(m, n)
        error = (layer.base_matrix() - weight).abs()
        assert float(error.max()) <= 0.16 * float(weight.abs().max()), name
        assert float(error.mean()) < 0.15 * float(weight.abs().mean()), name
    assert stored < 0.2 * dense  # about 4.5 bits a weight against 32, padding and scales included


def test_forward_and_backward_train_only_the_adapters_and_the_biases():
    model, _ = _qlora_unet()
    layers = dp.lora_layers(model)
    codes = {n: layer.base_codes.clone() for n, layer in layers}
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    inputs = _inputs()
    losses = optimize(opt, lambda: model(*inputs).square().mean(), 5)
    assert losses[-1] < losses[0]
    for name, layer in layers:
        assert {k for k, p in layer.named_parameters() if p.requires_grad} <= {"up", "down", "bias"}
        assert layer.up.grad is not None and layer.up.grad.abs().max() > 0, name
        assert layer.down.grad is not None and layer.down.grad.abs().max() > 0, name
        assert torch.equal(layer.base_codes, codes[name]), name  # the base stays frozen
        delta = layer.effective_weight().detach().reshape(layer.matrix_shape) - layer.base_matrix()
        expected = layer.alpha * layer.up.detach() @ layer.down.detach()
        torch.testing.assert_close(delta, expected, rtol=1e-4, atol=1e-6)


def test_the_ema_averages_the_effective_weights_exactly():
    model, _ = _qlora_unet()
    ema = dp.EMA(model, power=0.75)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    inputs = _inputs()
    averaged = dict(ema.averaged.named_modules())
    expected: dict[str, torch.Tensor] = {}
    for step in range(3):
        optimize(opt, lambda: model(*inputs).square().mean(), 1)
        weight = 1.0 - ema.decay()
        ema.update(model)
        for name, layer in dp.lora_layers(model):
            now = layer.effective_weight().detach()
            expected[name] = now if step == 0 else (1 - weight) * expected[name] + weight * now
            torch.testing.assert_close(averaged[name].weight, expected[name], rtol=1e-5, atol=1e-7)


def test_state_dicts_round_trip_through_weights_only_checkpoints():
    from drift_policy.qlora import inject_qlora

    model, _ = _qlora_unet()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    inputs = _inputs()
    optimize(opt, lambda: model(*inputs).square().mean(), 3)
    state = save_load(model.state_dict())
    assert all(not type(t).__name__.startswith("NF4") for t in state.values())  # plain tensors
    again = make_unet(dtype=torch.float32, seed=5)
    inject_qlora(again, 4)
    again.load_state_dict(state)
    with torch.no_grad():
        torch.testing.assert_close(again(*inputs), model(*inputs), rtol=0, atol=0)
    # A plain network loading the state dict non-strictly gets the effective weights.
    plain = make_unet(dtype=torch.float32, seed=5)
    plain.load_state_dict(state, strict=False)
    with torch.no_grad():
        torch.testing.assert_close(plain(*inputs), model(*inputs), rtol=1e-5, atol=1e-6)
    # An edited weight entry is refused, as for LoRA.
    name = dp.lora_layers(model)[0][0]
    state[f"{name}.weight"] = state[f"{name}.weight"] + 1.0
    with pytest.raises(RuntimeError, match="disagrees with the parts"):
        again.load_state_dict(state)


def test_a_merge_quantises_the_merged_weight_again():
    model, _ = _qlora_unet(rank=4)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=5e-2)
    inputs = _inputs()
    optimize(opt, lambda: model(*inputs).square().mean(), 5)
    _, layer = dp.lora_layers(model)[2]
    before = layer.effective_weight().detach().clone()
    codes = layer.base_codes.clone()
    dp.set_lora_rank(model, 2, optimizer=opt)
    assert layer.current_rank == 2 and torch.count_nonzero(layer.up) == 0
    assert layer.base_codes.dtype == torch.uint8 and not torch.equal(layer.base_codes, codes)
    # The merged weight, quantised: the base now holds it up to NF4's error.
    after = layer.effective_weight().detach()
    assert float((after - before).abs().max()) <= 0.16 * float(before.abs().max())
    assert not torch.equal(after, before)


def test_bad_arguments_are_refused_by_name():
    from drift_policy.qlora import inject_qlora

    for bad in (3, 0, 1.5, True):
        with pytest.raises(ValueError, match=r"block_size must be an even int >= 2"):
            inject_qlora(conv_net(dtype=torch.float32), 2, block_size=bad)
    with pytest.raises(dp.InvalidRankError, match="rank must be >= 1"):
        inject_qlora(conv_net(dtype=torch.float32), 0)
