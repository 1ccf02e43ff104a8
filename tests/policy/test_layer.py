"""The SVD split of one layer: what is trainable, what is frozen, and what changes on re-split."""

from __future__ import annotations

import copy
import functools

import pytest
import torch
from policy_helpers import make_unet, optimize, rel_err, unet_inputs
from torch import nn

import drift_policy as dp
from drift_policy.modulation import svd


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
    for rank in (3, 9):  # small layers split exactly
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
    dp.set_rank(net, 18, optimizer=None)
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


@pytest.mark.parametrize("route", ["auto", "iterate"])
@pytest.mark.parametrize("shape", [(30, 80), (80, 30), (200, 600)])
@pytest.mark.parametrize("rank", [3, 7, 60])
@pytest.mark.parametrize("decay", [2.0, 8.0])
def test_split_routes_match_a_full_svd(shape, rank, decay, route):
    """Both routes of split_dense (subspace iteration, forced here where the subspace fits;
    the Gram matrix) keep the top energy, give orthonormal factors and the exact residual;
    with well-separated singular values (steep decay) they give the top triplets themselves."""
    torch.manual_seed(0)
    m, n = shape
    q1, _ = torch.linalg.qr(torch.randn(m, m, dtype=torch.float64))
    q2, _ = torch.linalg.qr(torch.randn(n, n, dtype=torch.float64))
    k = min(m, n)
    sv = torch.logspace(0, -decay, k, dtype=torch.float64)
    w = (q1[:, :k] * sv) @ q2[:, :k].t()
    rank = min(rank, k - 1)
    u, s, vh, frozen = svd.split_dense(w, rank, route=route)
    kept = ((u * s) @ vh).square().sum() / sv[:rank].square().sum()
    assert 0.9999 <= float(kept) <= 1 + 1e-12
    assert torch.allclose(s, sv[:rank], rtol=1e-4)
    eye = torch.eye(rank, dtype=torch.float64)
    assert torch.allclose(u.t() @ u, eye, atol=1e-8) and torch.allclose(vh @ vh.t(), eye, atol=1e-8)
    assert rel_err(frozen + (u * s) @ vh, w) < 1e-13
    if decay == 8.0:
        assert rel_err((u * s) @ vh, _best_rank(w, rank)) < 1e-6


@pytest.mark.parametrize(("decay", "orthonormal_atol"), [(1.0, 5e-6), (3.0, 5e-5)])
def test_float32_gram_route_keeps_factors_orthonormal(decay, orthonormal_atol):
    """A float32 weight split through the Gram matrix (rank 150 of 256: the exact route)
    decomposes the Gram matrix in float32 only while the kept singular values stay within a
    factor 10 of the largest; past that (s_r / s_1 = 0.018 here) float32 eigenvectors would
    leave the right factors 2e-4 from orthonormal, so it is redone in float64."""
    torch.manual_seed(0)
    m, n, rank = 256, 1024, 150
    q1, _ = torch.linalg.qr(torch.randn(m, m, dtype=torch.float64))
    q2, _ = torch.linalg.qr(torch.randn(n, m, dtype=torch.float64))
    w = ((q1 * torch.logspace(0, -decay, m, dtype=torch.float64)) @ q2.t()).float()
    u, s, vh, frozen = svd.split_dense(w, rank)
    eye = torch.eye(rank)
    assert (u.t() @ u - eye).abs().max() < orthonormal_atol
    assert (vh @ vh.t() - eye).abs().max() < orthonormal_atol
    assert rel_err(frozen + (u * s) @ vh, w) < 1e-6
    exact = torch.linalg.svdvals(w.double())[:rank].square().sum()
    assert float(((u * s) @ vh).double().square().sum() / exact) >= 0.9999


@pytest.mark.parametrize("shape", [(600, 900), (900, 600)])
def test_gram_route_of_a_large_weight_matches_a_full_svd(shape):
    """At 512 rows and more the Gram matrix is built in blocks of rows (its lower triangle and
    diagonal blocks only: what the eigendecomposition reads). The exact route at rank 400 of
    600 still gives the top triplets, orthonormal factors and the exact residual, wide and
    tall."""
    torch.manual_seed(0)
    m, n = shape
    k = min(m, n)
    q1, _ = torch.linalg.qr(torch.randn(m, k, dtype=torch.float64))
    q2, _ = torch.linalg.qr(torch.randn(n, k, dtype=torch.float64))
    sv = torch.logspace(0, -3, k, dtype=torch.float64)
    w = (q1 * sv) @ q2.t()
    side = w if m <= n else w.t()
    gram = svd._lower_gram(side)
    assert rel_err(gram.tril(), (side @ side.t()).tril()) < 1e-14
    rank = 400
    u, s, vh, frozen = svd.split_dense(w, rank)
    assert rel_err(s, sv[:rank]) < 1e-10
    eye = torch.eye(rank, dtype=torch.float64)
    assert torch.allclose(u.t() @ u, eye, atol=1e-8) and torch.allclose(vh @ vh.t(), eye, atol=1e-8)
    assert rel_err(frozen + (u * s) @ vh, w) < 1e-13
    assert rel_err((u * s) @ vh, _best_rank(w, rank)) < 1e-8


def test_rank_deficient_weights_fall_back_to_a_full_svd():
    w = torch.randn(20, 3, dtype=torch.float64) @ torch.randn(3, 40, dtype=torch.float64)
    for rank in (2, 6):  # subspace iteration, then the Gram route would divide by ~0
        u, s, vh, frozen = svd.split_dense(w, rank)
        assert torch.isfinite(vh).all() and torch.isfinite(frozen).all()
        assert rel_err(frozen + (u * s) @ vh, w) < 1e-12
    zero = dp.modulate(nn.Conv1d(4, 8, 3), rank=2)
    with torch.no_grad():
        zero.u.zero_()
        zero.w_frozen.zero_()
    zero.set_rank(1)  # all-zero factors: no Cholesky, no division by zero
    assert torch.count_nonzero(zero.effective_weight()) == 0


@functools.cache
def _trained_state(rank, steps, dims):
    model = make_unet(dims, dtype=torch.float32)
    dp.modulate(model, rank=rank)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    inputs = unet_inputs(batch=16, dtype=torch.float32)
    target = torch.randn(16, 8, 3, generator=torch.Generator().manual_seed(0))
    optimize(opt, lambda: (model(*inputs) - target).square().mean(), steps)
    return model


def _trained_unet(rank, steps=40, dims=(64, 128, 256)):
    """A U-Net trained for ``steps`` Adam steps at lr 1e-3 from a split at ``rank``: its
    weights have moved well away from the split (a fresh copy per call)."""
    model = copy.deepcopy(_trained_state(rank, steps, dims))
    return model, torch.optim.Adam(model.parameters(), lr=1e-3)


@pytest.mark.parametrize(("start", "rank"), [(64, 32), (64, 60), (48, 60), (32, 8), (128, 64)])
def test_rank_change_keeps_the_top_energy_and_the_function(start, rank):
    """After real Adam steps the trainable part holds at least 0.999 of the exact top-r
    spectral energy of each weight, and the effective weight is unchanged (float32)."""
    model, opt = _trained_unet(start)
    before = {
        n: layer.effective_weight().detach().reshape(layer.matrix_shape).double()
        for n, layer in dp.modulated_layers(model)
    }
    dp.set_rank(model, rank, optimizer=opt)
    worst = 1.0
    for name, layer in dp.modulated_layers(model):
        assert rel_err(layer.effective_weight().reshape(layer.matrix_shape), before[name]) < 1e-6
        if layer.is_dense:
            continue
        exact = torch.linalg.svdvals(before[name])[: layer.current_rank].square().sum()
        kept = (layer.u.double() * layer.s.double()) @ layer.vh.double()
        worst = min(worst, float(kept.square().sum() / exact))
    assert worst >= 0.999, worst


def test_canonical_signs_make_every_route_give_the_same_factors():
    """The same weight split by different routes (subspace iteration from a range finder,
    from earlier factors at another rank, the exact Gram route, a full SVD) gives the same
    factors, not the same up to a sign per triplet: what makes a re-split a function of the
    weight alone, so that replicas whose decompositions return other signs stay in step."""
    torch.manual_seed(0)
    m, n, rank = 200, 600, 10
    q1, _ = torch.linalg.qr(torch.randn(m, m, dtype=torch.float64))
    q2, _ = torch.linalg.qr(torch.randn(n, n, dtype=torch.float64))
    w = (q1 * torch.logspace(0, -6, m, dtype=torch.float64)) @ q2[:, :m].t()
    routes = {
        "range finder": svd.split_dense(w, rank, route="iterate"),
        "exact": svd.split_dense(w, rank, route="exact"),
        "from rank 40": svd.resplit(*svd.split_dense(w, 40), rank, route="iterate"),
        "from rank 4": svd.resplit(*svd.split_dense(w, 4), rank, route="iterate"),
    }
    u, sigma, vh = torch.linalg.svd(w, full_matrices=False)
    exact = svd.canonical_signs(u[:, :rank], vh[:rank])
    # One flipped triplet of ten is a relative error of 2 / sqrt(10) = 0.63; the iterative
    # routes agree with the SVD to about 1e-5 on this slowly decaying spectrum.
    for name, (u, s, vh, _) in routes.items():
        assert rel_err(s, sigma[:rank]) < 1e-8, name
        assert rel_err(u, exact[0]) < 1e-3, name
        assert rel_err(vh, exact[1]) < 1e-3, name


def test_the_route_is_chosen_by_cost():
    """The subspace iteration only where its work up to the first convergence check fits in
    a quarter of the exact split's: never at the paper's widest layer from rank 128 (at 256 it
    used to run 8 steps on a flat spectrum and then fall back), at small ranks from a cold
    start and from a warm one, and never where the subspace is over half the layer."""
    assert svd.choose_route(2048, 10240, 256, warm=False) == "exact"
    assert svd.choose_route(2048, 10240, 256, warm=True) == "exact"
    assert svd.choose_route(2048, 10240, 128, warm=False) == "exact"
    assert svd.choose_route(2048, 10240, 64, warm=False) == "iterate"
    assert svd.choose_route(2048, 10240, 64, warm=True) == "iterate"
    assert svd.choose_route(64, 320, 8, warm=True) == "exact"  # k = 40 of 64
    # Costs grow with the rank, and the exact route's with the size.
    assert svd.exact_cost(2048, 10240, 256) > svd.exact_cost(2048, 10240, 32)
    assert svd.step_cost(2048, 10240, 512) > 4 * svd.step_cost(2048, 10240, 64)
    with pytest.raises(ValueError, match="route must be one of"):
        svd.split_dense(torch.randn(8, 12), 2, route="fast")


def test_a_forced_iteration_that_cannot_converge_falls_back_exactly():
    """On a flat spectrum (a random weight) the forced iteration does not settle in 8 steps
    and the exact split takes over: same result as the exact route."""
    w = torch.randn(400, 1200, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    forced = svd.split_dense(w, 20, route="iterate")
    exact = svd.split_dense(w, 20, route="exact")
    for a, b in zip(forced, exact, strict=True):
        assert rel_err(a, b) < 1e-8


def _best_rank(w, r):
    u, s, vh = torch.linalg.svd(w, full_matrices=False)
    return (u[:, :r] * s[:r]) @ vh[:r]
