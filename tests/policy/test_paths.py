"""Every compute path gives the reference path's outputs and gradients; the gradients are right;
the path rule counts the multiply-adds each path really makes."""

from __future__ import annotations

import pytest
import torch
from policy_helpers import make_unet, rel_err, unet_inputs
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

import drift_policy as dp
from drift_policy.modulation import paths, set_compute_path

LAYERS = {
    "conv": lambda: nn.Conv1d(6, 10, 5, padding=2),
    "conv_stride_dilation": lambda: nn.Conv1d(6, 10, 3, stride=2, dilation=2, padding=3),
    "conv_reflect": lambda: nn.Conv1d(6, 10, 3, padding=1, padding_mode="reflect"),
    "conv_circular": lambda: nn.Conv1d(6, 10, 4, padding=2, padding_mode="circular"),
    "conv_same": lambda: nn.Conv1d(6, 10, 3, padding="same", dilation=2),
    "conv_same_even": lambda: nn.Conv1d(6, 10, 4, padding="same"),  # asymmetric padding
    "conv_valid_k1_stride": lambda: nn.Conv1d(6, 10, 1, stride=2),
    "conv_no_bias": lambda: nn.Conv1d(6, 10, 1, bias=False),
    "conv_groups": lambda: nn.Conv1d(6, 10, 3, groups=2, padding=1),
    "conv_transpose": lambda: nn.ConvTranspose1d(6, 10, 4, stride=2, padding=1),
    "conv_transpose_outpad": lambda: nn.ConvTranspose1d(6, 10, 3, stride=2, output_padding=1),
    "linear": lambda: nn.Linear(6, 10),
}


def _layer(name, rank=3, seed=0):
    torch.manual_seed(seed)
    base = LAYERS[name]().double()
    return dp.modulate(base, rank=rank, layers=(type(base),))


def _input(kind, requires_grad=True, batch=3):
    shape = (batch, 7, 6) if kind == "linear" else (batch, 6, 11)
    return torch.randn(*shape, dtype=torch.float64, requires_grad=requires_grad)


def _grads(layer, x, dy):
    params = [layer.u, layer.s, layer.vh] + ([layer.bias] if layer.bias is not None else [])
    inputs = [x, *params] if x.requires_grad else params
    y = layer(x)
    return y, torch.autograd.grad(y, inputs, dy)


@pytest.mark.parametrize("name", sorted(LAYERS))
@pytest.mark.parametrize("needs_input_grad", [True, False])
def test_paths_match_reference(name, needs_input_grad):
    layer = _layer(name)
    x = _input(layer.spec.kind, needs_input_grad)
    plain = layer.to_plain()
    with torch.no_grad():
        y_plain = plain(x)
    layer.path = "reference"
    y_ref = layer(x)
    assert rel_err(y_ref, y_plain) < 1e-12
    dy = torch.randn_like(y_ref)
    y_ref, g_ref = _grads(layer, x, dy)
    for path in paths.PATHS:
        layer.path = path
        y, g = _grads(layer, x, dy)
        assert rel_err(y, y_ref) < 1e-12, path
        for a, b in zip(g, g_ref, strict=True):
            assert rel_err(a, b) < 1e-11, path
    # Without factor gradients, both ways of computing (recomposed or factorised) agree too.
    layer.path = "auto"
    for factorised in (False, True):
        w = paths.FactoredWeight(layer.w_frozen, layer.u, layer.s, layer.vh)
        y = paths.frozen(layer.spec, x, w, layer.bias, None, factorised)
        assert rel_err(y, y_ref) < 1e-12, factorised
        if needs_input_grad:
            (gx,) = torch.autograd.grad(y, x, dy)
            assert rel_err(gx, g_ref[0]) < 1e-11, factorised


@pytest.mark.parametrize(
    "name", ["conv", "conv_stride_dilation", "conv_reflect", "conv_same_even", "linear"]
)
def test_gradients_against_finite_differences(name):
    layer = _layer(name, rank=2, seed=1)
    x = _input(layer.spec.kind, batch=2)
    frozen = layer.w_frozen.clone()
    spec = layer.spec
    for path in paths.PATHS:

        def f(x, u, s, vh, b, path=path):
            return paths.train(path, spec, x, paths.FactoredWeight(frozen, u, s, vh), b, None)

        args = (
            x,
            *(t.detach().clone().requires_grad_() for t in (layer.u, layer.s, layer.vh)),
            layer.bias.detach().clone().requires_grad_(),
        )
        assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7), path


@pytest.mark.parametrize(
    ("layer", "shape", "rank"),
    [
        (nn.Conv1d(16, 32, 5, padding=2), (8, 16, 12), 4),
        (nn.Conv1d(64, 64, 3, stride=2, padding=1), (4, 64, 16), 16),
        (nn.Conv1d(24, 8, 1), (4, 24, 9), 3),
        (nn.Conv1d(8, 12, 3, dilation=2, padding=2), (2, 8, 10), 5),
    ],
)
@pytest.mark.parametrize("needs_dx", [True, False])
def test_the_rule_counts_the_multiply_adds_each_path_makes(layer, shape, rank, needs_dx):
    """The rule compares ``paths.training_costs``; PyTorch's flop counter sees exactly those
    multiply-adds (matrix products and convolutions) in a forward and backward pass."""
    modulated = dp.modulate(layer, rank=rank)
    x = torch.randn(shape, requires_grad=needs_dx)
    costs = paths.training_costs(modulated.spec, rank, shape, needs_dx)
    assert set(costs) == set(paths.PATHS)
    for path in paths.PATHS:
        modulated.path = path
        with FlopCounterMode(display=False) as counter:
            modulated(x).square().sum().backward()
        assert counter.get_total_flops() == 2 * costs[path], path
    modulated.path = "auto"
    assert modulated.choose_path(x) == min(costs, key=costs.get)


def test_the_rule_picks_what_the_shapes_favour():
    """Large, short, low rank: no recomposition; small and long: the plain layer's kernels."""
    wide = dp.modulate(nn.Conv1d(1024, 1024, 5, padding=2), rank=32)
    assert wide.choose_path(torch.empty(64, 1024, 4, requires_grad=True)) == "factored"
    long = dp.modulate(nn.Conv1d(32, 32, 5, padding=2), rank=16)
    assert long.choose_path(torch.empty(64, 32, 16, requires_grad=True)) == "reference"
    middle = dp.modulate(nn.Conv1d(256, 256, 5, padding=2), rank=64)
    assert middle.choose_path(torch.empty(256, 256, 4, requires_grad=True)) == "recompose"
    other = dp.modulate(nn.ConvTranspose1d(64, 64, 4, 2, 1), rank=4, layers=(nn.ConvTranspose1d,))
    assert paths.training_costs(other.spec, 4, (8, 64, 4), True).keys() == {"reference"}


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
        set_compute_path(model, path)
        loss = model(*inputs).square().mean()
        loss.backward()
        results[path] = (loss.detach(), [p.grad for p in model.parameters()])
    loss_ref, grads_ref = results["reference"]
    for path, (loss, grads) in results.items():
        assert rel_err(loss, loss_ref) < 1e-12, path
        for a, b in zip(grads, grads_ref, strict=True):
            assert rel_err(a, b) < 1e-10, path
    with pytest.raises(ValueError, match="path must be one of"):
        set_compute_path(model, "merged")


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


def test_unbatched_input():
    layer = _layer("conv")
    x = torch.randn(6, 11, dtype=torch.float64)
    y_ref = layer.to_plain()(x)
    for path in paths.PATHS:
        layer.path = path
        assert rel_err(layer(x), y_ref) < 1e-12, path
