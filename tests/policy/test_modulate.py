"""modulate / set_rank / demodulate preserve what real networks compute."""

from __future__ import annotations

import pytest
import torch
from policy_helpers import (
    conv_net,
    diffusers_inputs,
    make_diffusers_unet,
    make_unet,
    rel_err,
    unet_inputs,
)
from torch import nn

import drift_policy as dp
from drift_policy.adapted.spec import LayerSpec
from drift_policy.diffusion.unet import ConditionalUnet1D


@pytest.mark.parametrize("down_dims", [(16, 32), (16, 32, 64), (24, 48, 96)])
def test_reference_unet_outputs_preserved_through_random_rank_changes(down_dims):
    model = make_unet(down_dims)
    inputs = unet_inputs()
    with torch.no_grad():
        y0 = model(*inputs)
    dp.modulate(model)
    with torch.no_grad():
        assert torch.equal(model(*inputs), y0)  # full rank: the very same computation
    top = dp.max_rank(model)
    assert top == max(down_dims)
    g = torch.Generator().manual_seed(7)
    for _ in range(12):
        rank = int(torch.randint(1, top + 1, (1,), generator=g))
        dp.set_rank(model, rank, optimizer=None)
        assert all(r == min(rank, m) for r, m in dp.ranks(model).values())
        with torch.no_grad():
            assert rel_err(model(*inputs), y0) < 1e-12, rank
    plain = dp.demodulate(model)
    assert not dp.modulated_layers(plain)
    assert not any(isinstance(m, dp.RankModulated) for m in plain.modules())
    with torch.no_grad():
        assert rel_err(plain(*inputs), y0) < 1e-12


def test_float32_outputs_within_1e5_after_each_change_up_and_down():
    model = make_unet((32, 64, 128), dtype=torch.float32)
    inputs = unet_inputs(batch=8, dtype=torch.float32)
    with torch.no_grad():
        y0 = model(*inputs)
    dp.modulate(model)
    worst = 0.0
    previous = y0
    for rank in (64, 8, 100, 1, 128, 33, 2, 90, 5):
        dp.set_rank(model, rank, optimizer=None)
        with torch.no_grad():
            y = model(*inputs)
        step_err = rel_err(y, previous)
        worst = max(worst, step_err, rel_err(y, y0))
        assert step_err <= 1e-5, (rank, step_err)
        previous = y
    assert worst <= 1e-5
    assert worst > 0  # float32 rounding is real: the check measures something


def test_diffusers_unet1d_outputs_preserved():
    model = make_diffusers_unet()
    x, t = diffusers_inputs()
    with torch.no_grad():
        y0 = model(x, t).sample
    dp.modulate(model, layers=(nn.Conv1d, nn.Linear))
    n_conv = sum(isinstance(m, nn.Conv1d) for m in make_diffusers_unet().modules())
    n_lin = sum(isinstance(m, nn.Linear) for m in make_diffusers_unet().modules())
    assert len(dp.modulated_layers(model)) == n_conv + n_lin
    for rank in (3, 17, 1, 32, 9):
        dp.set_rank(model, rank, optimizer=None)
        with torch.no_grad():
            assert rel_err(model(x, t).sample, y0) < 1e-12
    plain = dp.demodulate(model)
    with torch.no_grad():
        assert rel_err(plain(x, t).sample, y0) < 1e-12


def test_every_layer_setting_preserved():
    net = conv_net()
    x = torch.randn(3, 4, 20, dtype=torch.float64)
    with torch.no_grad():
        y0 = net(x)
    dp.modulate(net, layers=(nn.Conv1d, nn.ConvTranspose1d))
    for rank in (1, 5, 12, 24, 3):
        dp.set_rank(net, rank, optimizer=None)
        with torch.no_grad():
            assert rel_err(net(x), y0) < 1e-12, rank
    plain = dp.demodulate(net)
    for original, restored in zip(conv_net().modules(), plain.modules(), strict=True):
        assert type(original) is type(restored)
        if isinstance(original, (nn.Conv1d, nn.ConvTranspose1d)):
            for attr in ("stride", "padding", "dilation", "groups", "padding_mode"):
                assert getattr(original, attr) == getattr(restored, attr), attr
            assert (original.bias is None) == (restored.bias is None)
    with torch.no_grad():
        assert rel_err(plain(x), y0) < 1e-12


def test_conv_transpose_output_size_argument():
    layer = nn.ConvTranspose1d(6, 5, 4, stride=2, padding=1).double()
    x = torch.randn(2, 6, 7, dtype=torch.float64)
    y0 = layer(x, output_size=[15])
    wrapped = dp.modulate(layer, rank=2, layers=(nn.ConvTranspose1d,))
    y = wrapped(x, output_size=[15])
    assert y.shape == y0.shape == (2, 5, 15)
    assert rel_err(y, y0) < 1e-12


def test_exclude_names_and_patterns_really_exclude():
    model = make_unet()
    dp.modulate(model, exclude=("final", "down.0.*", "*.skip"))
    names = [n for n, _ in dp.modulated_layers(model)]
    assert names, "something must still be modulated"
    assert not any(n.startswith("final") or n.startswith("down.0.") for n in names)
    assert not any(n.endswith(".skip") for n in names)
    assert isinstance(model.final[1], nn.Conv1d)
    assert isinstance(model.down[0][0].conv1[0], nn.Conv1d)
    assert isinstance(model.down[1][0].conv1[0], dp.RankModulated)
    # Everything else that is a Conv1d was modulated.
    plain_convs = [n for n, m in model.named_modules() if type(m) is nn.Conv1d]
    assert all(n.startswith(("final", "down.0.")) or n.endswith(".skip") for n in plain_convs)


def test_linear_and_transpose_are_opt_in():
    model = make_unet()
    dp.modulate(model)
    kinds = {layer.spec.kind for _, layer in dp.modulated_layers(model)}
    assert kinds == {"conv1d"}
    model = make_unet()
    dp.modulate(model, layers=(nn.Conv1d, nn.ConvTranspose1d, nn.Linear))
    kinds = {layer.spec.kind for _, layer in dp.modulated_layers(model)}
    assert kinds == {"conv1d", "conv_transpose1d", "linear"}


def test_shared_layers_stay_shared_and_root_layer():
    shared = nn.Conv1d(4, 4, 3, padding=1).double()
    net = nn.Sequential(shared, nn.Mish(), shared).double()
    x = torch.randn(2, 4, 9, dtype=torch.float64)
    y0 = net(x)
    dp.modulate(net, rank=2)
    assert net[0] is net[2] and isinstance(net[0], dp.RankModulated)
    assert rel_err(net(x), y0) < 1e-12
    root = nn.Conv1d(4, 6, 3).double()
    y1 = root(x)
    wrapped = dp.modulate(root, rank=3)
    assert isinstance(wrapped, dp.RankModulated)
    assert rel_err(wrapped(x), y1) < 1e-12
    assert isinstance(dp.demodulate(wrapped), nn.Conv1d)


def test_module_containers_are_walked():
    class Holder(nn.Module):
        def __init__(self):
            super().__init__()
            self.attr = nn.Conv1d(3, 5, 3, padding=1)
            self.seq = nn.Sequential(nn.Conv1d(5, 5, 1))
            self.lst = nn.ModuleList([nn.Conv1d(5, 5, 3, padding=1)])
            self.dct = nn.ModuleDict({"odd key": nn.Conv1d(5, 3, 1)})

        def forward(self, x):
            return self.dct["odd key"](self.lst[0](self.seq(self.attr(x))))

    net = Holder().double()
    x = torch.randn(2, 3, 6, dtype=torch.float64)
    y0 = net(x)
    dp.modulate(net, rank=2)
    assert {n for n, _ in dp.modulated_layers(net)} == {"attr", "seq.0", "lst.0", "dct.odd key"}
    assert rel_err(net(x), y0) < 1e-12


def test_matrix_view_and_max_ranks():
    conv = nn.Conv1d(7, 20, 5)
    spec = LayerSpec.from_layer(conv, "c")
    assert spec.matrix_shape == (20, 35) and spec.max_rank == 20
    first = LayerSpec.from_layer(nn.Conv1d(3, 64, 5), "first")
    assert first.max_rank == 15  # min(C_out, C_in * k): more than the paper view's 3
    convt = LayerSpec.from_layer(nn.ConvTranspose1d(8, 6, 4, 2, 1), "t")
    assert convt.matrix_shape == (8, 24)
    lin = LayerSpec.from_layer(nn.Linear(9, 4), "l")
    assert lin.matrix_shape == (4, 9)


def test_paper_size_unet_has_r_max_2048():
    with torch.device("meta"):
        unet = ConditionalUnet1D(10, 128, (512, 1024, 2048))
    ranks = [
        LayerSpec.from_layer(m, n).max_rank
        for n, m in unet.named_modules()
        if isinstance(m, nn.Conv1d)
    ]
    assert max(ranks) == 2048
    shapes = [m.weight.shape for m in unet.modules() if isinstance(m, nn.Conv1d)]
    # The paper's (C_out * k, C_in) view would give 4096 for the first up-block conv.
    assert max(min(s[0] * s[2], s[1]) for s in shapes) == 4096


@pytest.mark.parametrize("rank", [1, 9, 40])
def test_model_trainable_count_matches_the_formula(rank):
    model = make_unet((16, 32, 64))
    total = dp.trainable_count(model)
    weights = sum(m.weight.numel() for m in model.modules() if isinstance(m, nn.Conv1d))
    dp.modulate(model, rank=rank)
    expected = total - weights
    for _, layer in dp.modulated_layers(model):
        m, n = layer.matrix_shape
        r = min(rank, layer.max_rank)
        expected += m * n if r == layer.max_rank else r * (m + n + 1)
    assert dp.trainable_count(model) == expected
    assert sum(layer.trainable_count() for _, layer in dp.modulated_layers(model)) == expected - (
        total - weights - sum(layer.bias.numel() for _, layer in dp.modulated_layers(model))
    )


def test_full_rank_keeps_the_parameter_objects():
    model = make_unet()
    before = {id(p) for p in model.parameters()}
    dp.modulate(model)
    assert {id(p) for p in model.parameters()} == before


def test_replacement_records_print_one_short_line_each():
    # What set_rank and set_lora_rank return is echoed in a REPL: the dataclass default
    # printed every layer and tensor (66,885 characters for one set_rank of the model).
    model = dp.modulate(make_unet((16, 32, 64)))
    opt = torch.optim.Adam(model.parameters())
    changes = dp.set_rank(model, 4, optimizer=opt)
    assert repr(changes[0]) == (
        "Replacement('down.0.0.conv1.0', rank 15 -> 4: "
        "weight (16, 3, 5) -> u (16, 4), s (4,), vh (4, 15))"
    )
    back = dp.set_rank(model, 64, optimizer=opt)
    assert repr(back[0]).startswith("Replacement('down.0.0.conv1.0', rank 4 -> 15: u (16, 4)")
    lora = make_unet((16, 32, 64))
    dp.inject_lora(lora, 8)
    reinjected = dp.set_lora_rank(lora, 2, torch.optim.Adam(lora.parameters()))
    for record in (*changes, *back, *reinjected):
        text = repr(record)
        assert "\n" not in text and "tensor" not in text and len(text) < 120, text
        assert text.startswith(f"Replacement({record.name!r}, rank {record.old_rank} -> ")
    assert len(repr(changes)) < 100 * len(changes)
