"""The SVD split of one layer: what is trainable, what is frozen, and what changes on re-split."""

from __future__ import annotations

import pytest
import torch
from policy_helpers import optimize, rel_err
from torch import nn

import drift_policy as dp


def _layer(rank, shape=(12, 5, 3), seed=0):
    torch.manual_seed(seed)
    conv = nn.Conv1d(shape[1], shape[0], shape[2], padding=1).double()
    return conv, dp.modulate(nn.Sequential(conv), rank=rank)[0]


@pytest.mark.parametrize("rank", [1, 4, 11])
def test_frozen_part_holds_the_smallest_singular_values(rank):
    conv, layer = _layer(rank)
    full = torch.linalg.svdvals(conv.weight.detach().reshape(12, -1))
    assert torch.allclose(layer.s.detach(), full[:rank], rtol=1e-10, atol=0)
    frozen = torch.linalg.svdvals(layer.w_frozen)
    assert torch.allclose(frozen[: 12 - rank], full[rank:], rtol=1e-9, atol=1e-12)
    assert float(frozen.max()) <= float(layer.s.detach().min()) + 1e-12
    # The factors are orthonormal and the parts are complementary.
    eye = torch.eye(rank, dtype=torch.float64)
    assert torch.allclose(layer.u.t() @ layer.u, eye, atol=1e-10)
    assert torch.allclose(layer.vh @ layer.vh.t(), eye, atol=1e-10)
    assert torch.allclose(
        layer.u.t() @ layer.w_frozen, torch.zeros(rank, 15, dtype=torch.float64), atol=1e-10
    )


def test_frozen_part_stays_smallest_after_training_and_resplit():
    _conv, layer = _layer(6)
    opt = torch.optim.SGD(layer.parameters(), lr=0.5)
    x = torch.randn(8, 5, 10, dtype=torch.float64)
    optimize(opt, lambda: (layer(x) ** 2).mean(), 5)
    effective = layer.effective_weight().detach().reshape(12, -1)
    for rank in (3, 9):
        layer.set_rank(rank)
        sv = torch.linalg.svdvals(effective)
        assert torch.allclose(layer.s.detach(), sv[:rank], rtol=1e-9)
        assert float(torch.linalg.svdvals(layer.w_frozen).max()) <= float(sv[rank]) * (1 + 1e-9)
        effective = layer.effective_weight().detach().reshape(12, -1)


def test_trainable_count_formula_and_which_tensors_are_parameters():
    _, layer = _layer(4)
    m, n, r = 12, 15, 4
    assert {k for k, _ in layer.named_parameters()} == {"u", "s", "vh", "bias"}
    assert {k for k, _ in layer.named_buffers()} == {"w_frozen", "rank"}
    assert layer.trainable_count() == r * (m + n + 1) + m
    assert dp.trainable_count(layer) == r * (m + n + 1) + m
    layer.set_rank(12)
    assert layer.is_dense and layer.trainable_count() == m * n + m
    assert {k for k, _ in layer.named_buffers()} == {"rank"}


def test_rank_change_adds_no_random_parameters_and_keeps_bias():
    _, a = _layer(5, seed=3)
    _, b = _layer(5, seed=3)
    torch.manual_seed(0)
    a.set_rank(2)
    torch.manual_seed(999)  # a different RNG state must not matter: nothing random is drawn
    b.set_rank(2)
    for key in ("u", "s", "vh", "w_frozen", "bias"):
        assert torch.equal(getattr(a, key), getattr(b, key)), key
    bias = a.bias
    a.set_rank(9)
    assert a.bias is bias


def test_rank_is_clipped_per_layer_and_model_rank_out_of_range():
    net = nn.Sequential(nn.Conv1d(2, 6, 3), nn.Conv1d(6, 20, 3)).double()
    dp.modulate(net, rank=5)
    assert dp.ranks(net) == {"0": (5, 6), "1": (5, 18)}
    dp.set_rank(net, 18)
    assert dp.ranks(net) == {"0": (6, 6), "1": (18, 18)}
    with pytest.raises(dp.InvalidRankError, match="19"):
        dp.set_rank(net, 19)


def test_reorthonormalize_keeps_weights_and_restores_orthonormality():
    _, layer = _layer(5)
    opt = torch.optim.Adam(layer.parameters(), lr=0.05)
    x = torch.randn(4, 5, 10, dtype=torch.float64)
    optimize(opt, lambda: (layer(x).sin() ** 2).mean(), 10)
    eye = torch.eye(5, dtype=torch.float64)
    assert not torch.allclose(layer.u.t() @ layer.u, eye, atol=1e-4)  # training drifted
    before = layer.effective_weight().detach().clone()
    y0 = layer(x).detach()
    dp.reorthonormalize(nn.Sequential(layer), optimizer=opt)
    assert rel_err(layer.effective_weight(), before) < 1e-12
    assert rel_err(layer(x), y0) < 1e-12
    assert torch.allclose(layer.u.t() @ layer.u, eye, atol=1e-10)
    assert torch.allclose(layer.vh @ layer.vh.t(), eye, atol=1e-10)
    assert {id(p) for p in opt.param_groups[0]["params"]} == {id(p) for p in layer.parameters()}


def test_gram_route_matches_full_svd_and_falls_back_when_ill_conditioned():
    from drift_policy.modulation.layer import _top_singular_triplets

    torch.manual_seed(0)
    for shape in ((30, 80), (80, 30)):
        w = torch.randn(*shape, dtype=torch.float64)
        u, s, vh = _top_singular_triplets(w, 7)
        assert torch.allclose(s, torch.linalg.svdvals(w)[:7], rtol=1e-10)
        assert torch.allclose((u * s) @ vh, _best_rank(w, 7), atol=1e-10)
    # Rank-deficient: the Gram route would divide by ~0; the full SVD is used.
    w = torch.randn(20, 3, dtype=torch.float64) @ torch.randn(3, 40, dtype=torch.float64)
    u, s, vh = _top_singular_triplets(w, 6)
    assert torch.isfinite(vh).all() and torch.allclose((u * s) @ vh, w, atol=1e-10)


def _best_rank(w, r):
    u, s, vh = torch.linalg.svd(w, full_matrices=False)
    return (u[:, :r] * s[:r]) @ vh[:r]
