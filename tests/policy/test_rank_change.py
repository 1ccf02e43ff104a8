"""The contract of a rank change (drift_policy.modulation.rank_change), one test per clause:
ranks checked, output kept, energy kept, first moments carried as documented, second moments
carried as documented."""

from __future__ import annotations

import re

import pytest
import torch
from policy_helpers import rel_err

import drift_policy as dp
from drift_policy.modulation.rank_change import RankChange

F64 = torch.float64


def _matrix(m, n, decay=2.0, seed=0):
    """An m x n float64 matrix with singular values 10^0 .. 10^-decay (distinct, so the top
    triplets are well defined)."""
    g = torch.Generator().manual_seed(seed)
    k = min(m, n)
    q1, _ = torch.linalg.qr(torch.randn(m, k, generator=g, dtype=F64))
    q2, _ = torch.linalg.qr(torch.randn(n, k, generator=g, dtype=F64))
    return (q1 * torch.logspace(0, -decay, k, dtype=F64)) @ q2.t()


def _effective(change: RankChange) -> torch.Tensor:
    if change.new is None:
        return change.weight
    u, s, vh = change.new
    return change.frozen + (u * s) @ vh


def _factor_grads(g, factors):
    """The factor gradients of a weight-space gradient ``g`` at ``factors`` (U, s, Vh)."""
    u, s, vh = factors
    return {"u": g @ vh.t() * s, "s": ((u.t() @ g) * vh).sum(1), "vh": s.unsqueeze(1) * (u.t() @ g)}


# -- 1. ranks -------------------------------------------------------------------------------


@pytest.mark.parametrize("rank", [0, -2, 13, True, 2.5, "3"])
def test_a_bad_rank_is_refused_naming_it(rank):
    w = _matrix(8, 12)
    frozen = torch.zeros(8, 12, dtype=F64)
    with pytest.raises(dp.InvalidRankError, match=re.escape(repr(rank))):
        RankChange.from_dense(w, rank)
    u, s, vh = torch.zeros(8, 3, dtype=F64), torch.ones(3, dtype=F64), torch.zeros(3, 12, dtype=F64)
    with pytest.raises(dp.InvalidRankError):
        RankChange.from_factors(u, s, vh, frozen, rank)


def test_a_dense_weight_at_full_rank_stays_dense():
    with pytest.raises(dp.InvalidRankError, match=r"rank 8 is outside 1\.\.7"):
        RankChange.from_dense(_matrix(8, 12), 8)


def test_the_record_checks_its_ranks_and_shapes():
    change = RankChange.from_dense(_matrix(8, 12), 3)
    u, s, vh = change.new
    with pytest.raises(dp.InvalidRankError, match="new_rank"):
        RankChange((8, 12), 8, 9, None, (u, s, vh), frozen=change.frozen)
    with pytest.raises(dp.DriftPolicyError, match="shapes"):
        RankChange((8, 12), 8, 4, None, (u, s, vh), frozen=change.frozen)
    with pytest.raises(dp.DriftPolicyError, match="dense weight"):
        RankChange((8, 12), 3, 8, (u, s, vh), (u, s, vh), frozen=change.frozen)
    with pytest.raises(dp.DriftPolicyError, match="frozen"):
        RankChange((8, 12), 8, 3, None, (u, s, vh))
    with pytest.raises(dp.DriftPolicyError, match="no weight"):
        RankChange((8, 12), 8, 3, None, (u, s, vh), frozen=change.frozen, weight=change.frozen)
    with pytest.raises(dp.DriftPolicyError, match="stays dense"):
        RankChange((8, 12), 8, 8, None, None, weight=change.frozen)


# -- 2. output kept -------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(20, 60), (60, 20)], ids=["wide", "tall"])
def test_every_route_keeps_the_effective_weight(shape):
    w = _matrix(*shape, decay=1.0)
    split = RankChange.from_dense(w, 5)
    assert (split.old_rank, split.new_rank) == (20, 5)
    assert rel_err(_effective(split), w) < 1e-13
    for rank in (2, 5, 11, 20):  # down, unchanged (a fresh split), up, back to dense
        change = RankChange.from_factors(*split.new, split.frozen, rank)
        assert change.new_rank == rank and (change.new is None) == (rank == 20)
        assert rel_err(_effective(change), w) < 1e-13, rank
    again = RankChange.reorthonormalized(*split.new, split.frozen)
    assert again.new_rank == again.old_rank == 5
    assert rel_err(_effective(again), w) < 1e-13


def test_nothing_random_enters():
    w = _matrix(30, 90)
    torch.manual_seed(1)
    a = RankChange.from_dense(w, 4)
    torch.manual_seed(2)
    b = RankChange.from_dense(w, 4)
    for x, y in zip((*a.new, a.frozen), (*b.new, b.frozen), strict=True):
        assert torch.equal(x, y)


# -- 3. energy kept -------------------------------------------------------------------------


@pytest.mark.parametrize(("start", "rank"), [(8, 4), (8, 16), (30, 40)])
def test_the_top_energy_is_kept_after_the_weight_moved(start, rank):
    """As after training: the trainable part moved, a frozen direction was lifted above the
    trainable ones. The new trainable part still holds the top energy, with orthonormal
    factors of a canonical sign."""
    g = torch.Generator().manual_seed(3)
    w = _matrix(100, 300, decay=1.5)
    split = RankChange.from_dense(w, start)
    u, s, vh = split.new
    u = u + 0.05 * torch.randn(u.shape, generator=g, dtype=F64)
    frozen = (
        split.frozen
        + 2.0
        * torch.outer(
            torch.randn(100, generator=g, dtype=F64), torch.randn(300, generator=g, dtype=F64)
        )
        / 300**0.5
    )
    moved = frozen + (u * s) @ vh
    change = RankChange.from_factors(u, s, vh, frozen, rank)
    nu, ns, nvh = change.new
    exact = torch.linalg.svdvals(moved)[:rank].square().sum()
    assert float(((nu * ns) @ nvh).square().sum() / exact) >= 0.999
    eye = torch.eye(rank, dtype=F64)
    assert torch.allclose(nu.t() @ nu, eye, atol=1e-10)
    assert torch.allclose(nvh @ nvh.t(), eye, atol=1e-10)
    pivots = nu.abs().argmax(0)
    assert (nu[pivots, torch.arange(rank)] > 0).all()


# -- 4. first moments -----------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(9, 18), (20, 12)], ids=["wide", "tall"])
def test_first_moments_from_a_dense_weight_are_exact(shape):
    g = torch.randn(*shape, dtype=F64)
    change = RankChange.from_dense(_matrix(*shape), 5)
    carried = change.carry_first({"weight": g})
    for key, expected in _factor_grads(g, change.new).items():
        assert rel_err(carried[key], expected) < 1e-12, key


@pytest.mark.parametrize("shape", [(9, 18), (20, 12)], ids=["wide", "tall"])
def test_first_moments_of_directions_trainable_before_are_exact(shape):
    """A rank decrease right after a split keeps directions that were all trainable."""
    g = torch.randn(*shape, dtype=F64)
    split = RankChange.from_dense(_matrix(*shape), 6)
    down = RankChange.from_factors(*split.new, split.frozen, 3)
    carried = down.carry_first(_factor_grads(g, split.new))
    for key, expected in _factor_grads(g, down.new).items():
        assert rel_err(carried[key], expected) < 1e-10, key


def test_directions_frozen_before_start_at_zero():
    g = torch.randn(9, 18, dtype=F64)
    split = RankChange.from_dense(_matrix(9, 18), 3)
    up = RankChange.from_factors(*split.new, split.frozen, 6)
    carried = up.carry_first(_factor_grads(g, split.new))
    old = _factor_grads(g, split.new)
    assert rel_err(carried["s"][:3], old["s"]) < 1e-10  # the trainable directions: kept
    assert float(carried["s"][3:].abs().max()) < 1e-12  # the lifted frozen ones: no history
    assert float(carried["u"][:, 3:].abs().max()) < 1e-12


def test_back_to_dense_the_smallest_consistent_gradient():
    g = torch.randn(9, 18, dtype=F64)
    split = RankChange.from_dense(_matrix(9, 18), 4)
    dense = RankChange.from_factors(*split.new, split.frozen, 9)
    moments = _factor_grads(g, split.new)
    d = dense.carry_first(moments)["weight"]
    for key, expected in _factor_grads(d, split.new).items():  # consistent with the moments
        assert rel_err(expected, moments[key]) < 1e-10, key
    u, _, vh = split.new
    pu, pv = u @ u.t(), vh.t() @ vh
    assert rel_err(d, pu @ g + g @ pv - pu @ g @ pv) < 1e-10  # the least-norm such gradient


# -- 5. second moments ----------------------------------------------------------------------


def test_second_moments_are_exact_when_directions_only_permute():
    """Re-orthonormalising orthonormal factors whose s is out of order permutes (and may flip)
    the triplets: the second moments follow the permutation exactly."""
    g = torch.Generator().manual_seed(0)
    u, _ = torch.linalg.qr(torch.randn(9, 3, generator=g, dtype=F64))
    vht, _ = torch.linalg.qr(torch.randn(18, 3, generator=g, dtype=F64))
    s = torch.tensor([1.0, 3.0, 2.0], dtype=F64)
    change = RankChange.reorthonormalized(u, s, vht.t(), torch.zeros(9, 18, dtype=F64))
    order = [1, 2, 0]
    assert rel_err(change.new[1], s[order]) < 1e-14
    tensors = {"u": u, "s": s, "vh": vht.t()}
    q = {k: torch.rand(t.shape, generator=g, dtype=F64) for k, t in tensors.items()}
    carried = change.carry_second(q)
    assert rel_err(carried["u"], q["u"][:, order]) < 1e-12
    assert rel_err(carried["s"], q["s"][order]) < 1e-12
    assert rel_err(carried["vh"], q["vh"][order]) < 1e-12


def test_moments_of_the_wrong_tensors_are_refused():
    change = RankChange.from_dense(_matrix(9, 18), 3)
    with pytest.raises(dp.DriftPolicyError, match="weight"):
        change.carry_first({"u": torch.zeros(9, 3)})
