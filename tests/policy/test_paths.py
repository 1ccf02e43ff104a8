"""Every compute path gives the reference path's outputs and gradients; the gradients are right."""

from __future__ import annotations

import pytest
import torch
from policy_helpers import make_unet, rel_err, unet_inputs
from torch import nn

import drift_policy as dp
from drift_policy.modulation import paths

LAYERS = {
    "conv": lambda: nn.Conv1d(6, 10, 5, padding=2),
    "conv_stride_dilation": lambda: nn.Conv1d(6, 10, 3, stride=2, dilation=2, padding=3),
    "conv_reflect": lambda: nn.Conv1d(6, 10, 3, padding=1, padding_mode="reflect"),
    "conv_same": lambda: nn.Conv1d(6, 10, 3, padding="same", dilation=2),
    "conv_no_bias": lambda: nn.Conv1d(6, 10, 1, bias=False),
    "conv_groups": lambda: nn.Conv1d(6, 10, 3, groups=2, padding=1),
    "conv_transpose": lambda: nn.ConvTranspose1d(6, 10, 4, stride=2, padding=1),
    "conv_transpose_outpad": lambda: nn.ConvTranspose1d(6, 10, 3, stride=2, output_padding=1),
    "linear": lambda: nn.Linear(6, 10),
}


def _input(kind, requires_grad=True):
    shape = (3, 7, 6) if kind == "linear" else (3, 6, 11)
    return torch.randn(*shape, dtype=torch.float64, requires_grad=requires_grad)


def _grads(layer, x, dy):
    params = [layer.u, layer.s, layer.vh] + ([layer.bias] if layer.bias is not None else [])
    inputs = [x, *params] if x.requires_grad else params
    y = layer(x)
    return y, torch.autograd.grad(y, inputs, dy)


@pytest.mark.parametrize("name", sorted(LAYERS))
@pytest.mark.parametrize("needs_input_grad", [True, False])
def test_paths_match_reference(name, needs_input_grad):
    torch.manual_seed(0)
    layer = dp.modulate(LAYERS[name]().double(), rank=3, layers=(type(LAYERS[name]()),))
    x = _input(layer.spec.kind, needs_input_grad)
    layer.path = "reference"
    y_ref = layer(x)
    dy = torch.randn_like(y_ref)
    y_ref, g_ref = _grads(layer, x, dy)
    allowed = [p for p in paths.PATHS if p != "reference"] if layer.spec.factorisable else []
    for path in allowed:
        layer.path = path
        y, g = _grads(layer, x, dy)
        assert rel_err(y, y_ref) < 1e-12, path
        for a, b in zip(g, g_ref, strict=True):
            assert rel_err(a, b) < 1e-11, path
    layer.path = "auto"
    assert layer.choose_path(x) in (["reference", *allowed])


@pytest.mark.parametrize("name", ["conv_stride_dilation", "conv_transpose", "linear"])
def test_reference_gradients_against_finite_differences(name):
    torch.manual_seed(1)
    base = LAYERS[name]().double()
    layer = dp.modulate(base, rank=2, layers=(type(base),))
    x = _input(layer.spec.kind)
    frozen = layer.w_frozen.clone()
    spec = layer.spec

    for path in paths.PATHS if spec.factorisable else ("reference",):

        def f(x, u, s, vh, b, path=path):
            return paths.COMPUTE[path](spec, x, paths.Factors(frozen, u, s, vh), b)

        args = (
            x,
            *(
                t.detach().clone().requires_grad_()
                for t in (layer.u, layer.s, layer.vh, layer.bias)
            ),
        )
        assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7), path


def test_gradients_reach_exactly_the_trainable_factors_and_biases():
    model = make_unet()
    dp.modulate(model, rank=5)
    sample, t, cond = unet_inputs()
    model(sample, t, cond).square().mean().backward()
    factored = 0
    for name, layer in dp.modulated_layers(model):
        if not layer.is_dense:
            factored += 1
            assert not layer.w_frozen.requires_grad and layer.w_frozen.grad is None, name
        tensors = {**layer.trainable_tensors(), "bias": layer.bias}
        assert set(tensors) == ({"weight", "bias"} if layer.is_dense else {"u", "s", "vh", "bias"})
        for key, tensor in tensors.items():
            grad = tensor.grad
            assert grad is not None and torch.isfinite(grad).all(), (name, key)
            assert grad.abs().max() > 0, (name, key)
    assert factored >= 10
    with_grad = {id(p) for p in model.parameters() if p.grad is not None}
    assert with_grad == {id(p) for p in model.parameters() if p.requires_grad}
    buffers_with_grad = [
        n for n, b in model.named_buffers() if b.requires_grad or b.grad is not None
    ]
    assert buffers_with_grad == []


def test_whole_network_paths_agree():
    base = make_unet((16, 32, 64))
    inputs = unet_inputs()
    results = {}
    for path in (*paths.PATHS, "auto"):
        model = make_unet((16, 32, 64))
        model.load_state_dict(base.state_dict())
        dp.modulate(model, rank=6)
        dp.set_compute_path(model, path)
        loss = model(*inputs).square().mean()
        loss.backward()
        results[path] = (loss.detach(), [p.grad for p in model.parameters()])
    loss_ref, grads_ref = results["reference"]
    for path, (loss, grads) in results.items():
        assert rel_err(loss, loss_ref) < 1e-12, path
        for a, b in zip(grads, grads_ref, strict=True):
            assert rel_err(a, b) < 1e-10, path


def test_inference_cache_follows_optimizer_steps_and_rank_changes():
    torch.manual_seed(0)
    layer = dp.modulate(nn.Conv1d(4, 6, 3, padding=1).double(), rank=2)
    x = torch.randn(2, 4, 9, dtype=torch.float64)
    opt = torch.optim.SGD(layer.parameters(), lr=0.1)
    for _ in range(3):
        with torch.no_grad():
            cached = layer(x)
        layer.path = "reference"
        assert rel_err(cached, layer(x)) < 1e-14
        opt.zero_grad()
        layer(x).square().sum().backward()
        opt.step()
        with torch.no_grad():
            assert rel_err(layer(x), cached) > 1e-6  # the step is visible, not a stale cache
    dp.set_rank(nn.Sequential(layer), 4)
    with torch.no_grad():
        a = layer(x)
    layer.to(torch.float32).to(torch.float64)
    with torch.no_grad():
        assert rel_err(layer(x), a) < 1e-6


def test_frozen_weight_bias_outside_matches_plain():
    torch.manual_seed(0)
    conv = nn.Conv1d(5, 7, 3, padding=1).double()
    layer = dp.modulate(nn.Sequential(conv))[0]
    conv_ref = nn.Conv1d(5, 7, 3, padding=1).double()
    conv_ref.load_state_dict(conv.state_dict())
    layer.weight.requires_grad_(False)
    conv_ref.weight.requires_grad_(False)
    x = torch.randn(2, 5, 8, dtype=torch.float64, requires_grad=True)
    y, y_ref = layer(x), conv_ref(x)
    assert rel_err(y, y_ref) < 1e-14
    gx, gb = torch.autograd.grad(y.sin().sum(), (x, layer.bias))
    gx_ref, gb_ref = torch.autograd.grad(y_ref.sin().sum(), (x, conv_ref.bias))
    assert rel_err(gx, gx_ref) < 1e-13 and rel_err(gb, gb_ref) < 1e-13


def test_geometry_counts_the_taps_on_real_input():
    from drift_policy.modulation.spec import LayerSpec

    spec = LayerSpec.from_layer(nn.Conv1d(8, 8, 5, padding=2), "c")
    geo = spec.geometry((64, 8, 4))
    assert (geo.positions, geo.length) == (256, 4)
    assert geo.valid_fraction == pytest.approx(14 / 20)  # 3 + 4 + 4 + 3 of 4 * 5 taps
    assert spec.geometry((2, 8, 400)).valid_fraction > 0.99
    strided = LayerSpec.from_layer(nn.Conv1d(8, 8, 3, stride=2, padding=1), "d")
    assert strided.geometry((1, 8, 16)).positions == 8
    lin = LayerSpec.from_layer(nn.Linear(8, 3), "l")
    assert lin.geometry((5, 7, 8)).positions == 35


def test_cost_model_prefers_factorised_paths_only_at_low_rank():
    from drift_policy.modulation.cost_model import CPU_COST_MODEL as cost
    from drift_policy.modulation.spec import LayerSpec

    spec = LayerSpec.from_layer(nn.Conv1d(1024, 1024, 5, padding=2), "big")
    shape = (64, 1024, 4)
    plain = cost.estimate(spec, 1024, shape, "dense")
    frozen = cost.estimate(spec, 1024, shape, "frozen")
    low = min(cost.estimate(spec, 32, shape, p) for p in paths.PATHS)
    high = min(cost.estimate(spec, 1000, shape, p) for p in paths.PATHS)
    assert frozen < low < plain < high
    assert cost.choose(spec, 32, shape) in ("split", "split_gemm")
