"""The numerics of a rank change: a weight matrix W (m x n) split into its top-r singular
triplets and the frozen rest (used by :mod:`drift_policy.modulation.rank_change`, which states
what a rank change guarantees).

Every route ends in an exact residual, ``W_frozen = W - U diag(s) Vh``, so the layer's function
is preserved up to float rounding whatever the accuracy of the triplets. What the accuracy
decides is how much of W's top spectral energy becomes trainable; the goal is at least 0.999 of
the exact top-r energy ``sum(sigma_i^2, i <= r)``.

- :func:`split_dense` (the first split, or a plain checkpoint) and :func:`resplit` (a rank
  change of a factored layer, up or down) run a subspace iteration on the shorter side with
  k = max(2r, r + 32) columns and a Rayleigh-Ritz step after every power step, until one more
  step raises the kept energy by less than 5e-5 of it (at most 8 steps). The first split
  starts from a Gaussian range finder ``W Omega``; a rank change starts from the previous
  trainable directions (those with the largest ``s`` first), completed by range-finder
  directions of the frozen part when the new rank needs more directions than the old factors
  have. Training moves the top subspace away from the old factors (it can lift a frozen
  direction above a trainable one): measured on randomly initialised U-Nets after 50-200 Adam
  steps, the old factors with one power step kept only 0.94-0.99 of the exact top-r energy, a
  split of the trainable part alone 0.99-0.996; iterating until the energy settles keeps more
  than 0.9999. Each step costs two products with W, ``2 m n k`` multiply-adds.
- Which route runs is decided by cost before either is tried (:func:`choose_route`, in
  multiply-adds, the eigendecompositions counted at their measured cost): the iteration runs
  only where the work up to its first convergence check fits in a quarter of the exact
  split's, and it stops as soon as the energy's rate of rise says it cannot converge within
  that share. On the flat spectrum of an initial 2048 x 10240 weight the iteration does not
  converge in 8 steps, and used to cost 1.4-4.3 times the exact split at ranks 32 to 256
  before falling back.
- When the subspace would be more than half of the smaller side (high ranks), the cost rule
  says so, or the iteration does not converge, the split is exact: the eigendecomposition of
  the smaller Gram matrix (built where the decomposition reads it, in blocks of rows: about 0.56 of
  ``min(m, n)^2 max(m, n)`` multiply-adds at 2048 x 10240; the decomposition of that size is
  the dominant cost at the paper's size), in float32 for a float32 weight whose kept singular
  values are within a factor 10 of the largest, else in float64; or a full SVD when a division
  by small singular values would lose accuracy.
- :func:`reorthonormalized` (the appendix's re-orthonormalisation) takes the SVD of
  ``U diag(s) Vh`` in its own factors: Cholesky of the r x r Gram matrices, SVD of the core.

Every route computes the factor of the longer side from the weight and the factor of the
shorter side: ``Vh = diag(1/s) U^T W`` for a wide ``W`` (m <= n), ``U = W Vh^T diag(1/s)`` for
a tall one. So the new long-side factor is the old trainable part's share plus the frozen
part's, which is what lets the moment maps carry it without a product along the long side (the
contract of :class:`~drift_policy.modulation.rank_change.RankChange`).

Large products run in the weight's dtype (float16/bfloat16 in float32); the small k x k
problems of the subspace iteration run in float64. The range finder's Gaussian matrix comes
from a fixed seed on a local generator, so nothing depends on (or consumes) the global random
state. Every result has a canonical sign (the largest entry of each left singular vector is
positive): two layers with the same weight split into the same factors whatever sign a
decomposition returned, which makes re-splits deterministic and keeps data-parallel replicas in
step.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

F64 = torch.float64
#: Seed of the range finder's Gaussian test matrix (a local generator: global RNG untouched).
_SEED = 0x5EED
#: Stop the subspace iteration when one more step adds less than this share of the kept
#: energy; give up (and split exactly) after this many power steps.
_TOLERANCE = 5e-5
_MAX_STEPS = 8
#: The route is chosen by cost before it is tried, in multiply-adds: a symmetric
#: eigendecomposition of size k counts as this many times k^3 (measured against a float32
#: matrix product on one thread of the AMD EPYC: float32 5.4-8.4, float64 11-16 from k = 2048
#: down to 512).
_EIGH_F32, _EIGH_F64 = 6.0, 13.0
#: The subspace iteration runs only while its cost stays within this share of the exact
#: route's (it never beat the exact split in the measurements of 2026-12-24, on flat or
#: decaying spectra, so it is allowed little): a cold start that cannot fit its first
#: convergence check in it splits exactly at once, and an iteration that is not converging
#: fast enough to finish within it stops early.
_ITERATION_SHARE = 0.25
#: The Gram route of a float32 weight decomposes the Gram matrix in float32 (half the time of
#: float64 at 2048 x 2048) when the kept singular values stay within this factor of the
#: largest: measured at 2048 x 10240, rank 1500, the right factors' orthonormality error was
#: 3e-6 at s_r / s_1 = 0.32 and 2e-5 at 0.1 (float64: below 5e-6), 3e-4 at 0.03. Below the
#: floor the decomposition is redone in float64.
_FLOAT32_EIGH_FLOOR = 0.1


def working_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype large products run in: the weight's, or float32 for 16-bit weights."""
    return dtype if dtype in (torch.float32, torch.float64) else torch.float32


def canonical_signs(u: Tensor, vh: Tensor) -> tuple[Tensor, Tensor]:
    """Flip each triplet so that the largest-magnitude entry of its left vector is positive."""
    rank = u.shape[1]
    if rank == 0:
        return u, vh
    pivot = u.abs().argmax(dim=0)
    signs = torch.sign(u[pivot, torch.arange(rank, device=u.device)])
    signs[signs == 0] = 1.0
    return u * signs, vh * signs.unsqueeze(1)


def _eigh_desc(gram: Tensor, dtype: torch.dtype = F64) -> tuple[Tensor, Tensor]:
    """Eigenvalues (descending, clamped at 0) and eigenvectors of a symmetric matrix, computed
    in ``dtype`` and returned in float64."""
    evals, evecs = torch.linalg.eigh(gram.to(dtype))
    return evals.flip(0).clamp_min(0.0).to(F64), evecs.flip(1).to(F64)


def _orth(y: Tensor) -> Tensor:
    return torch.linalg.qr(y, mode="reduced")[0]


def _full_svd(matrix: Tensor, rank: int) -> tuple[Tensor, Tensor, Tensor]:
    """The exact (slow) route, for ill-conditioned or rank-deficient splits."""
    u, s, vh = torch.linalg.svd(matrix.to(F64), full_matrices=False)
    return u[:, :rank], s[:rank], vh[:rank]


def _well_conditioned(s: Tensor, dtype: torch.dtype) -> bool:
    """Whether dividing by ``s`` is safe: s_r / s_1 well above the Gram route's error."""
    if s.numel() == 0 or not bool(s[0] > 0):
        return False
    floor = 1e-6 if dtype == F64 else 3e-3
    return bool(s[-1] >= floor * s[0])


#: Rows per block of :func:`_lower_gram`; a side with fewer than twice as many rows takes
#: one full product.
_GRAM_BLOCK = 256


def _lower_gram(side: Tensor) -> Tensor:
    """``side @ side.T`` where ``torch.linalg.eigh`` reads it (by default the lower triangle):
    each block of rows times the rows up to the block's end, so the lower triangle and the
    diagonal blocks hold the product and the rest above them is zero. For b blocks that is
    (b + 1) / 2b of the full product's multiply-adds (2048 x 10240, one thread: 0.65-0.77 s
    against 1.21-1.27 s)."""
    short = side.shape[0]
    if short < 2 * _GRAM_BLOCK:
        return side @ side.t()
    gram = side.new_zeros(short, short)
    for start in range(0, short, _GRAM_BLOCK):
        stop = min(start + _GRAM_BLOCK, short)
        torch.mm(side[start:stop], side[:stop].t(), out=gram[start:stop, :stop])
    return gram


def _top_from_gram(matrix: Tensor, rank: int) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
    """Top triplets from the eigendecomposition of the smaller Gram matrix, and the frozen rest:
    the exact residual ``W - U diag(s) Vh``, or the projection onto the dropped eigenvectors,
    which is the residual only for eigenvectors orthogonal to float64 accuracy. The projection
    is taken only when the decomposition runs in float64 anyway (a float64 weight, or kept
    singular values below the float32 floor) and fewer directions are dropped than half the
    kept ones: a float64 decomposition costs about as much again as a float32 one (2048 x
    2048, one thread: 2.7 s against 1.5 s), more than the product it would save."""
    m, n = matrix.shape
    wide = m <= n
    side = matrix if wide else matrix.t()  # (short, long)
    short = side.shape[0]
    gram = _lower_gram(side)
    evals, evecs = _eigh_desc(gram, gram.dtype)
    s = evals[:rank].sqrt()
    precise = gram.dtype == F64
    if not precise and not bool(s[-1] >= _FLOAT32_EIGH_FLOOR * s[0]):
        evals, evecs = _eigh_desc(gram)  # float64: the vectors of small s need the digits
        s = evals[:rank].sqrt()
        precise = True
    project = precise and 2 * (short - rank) < rank
    if not _well_conditioned(s, matrix.dtype):
        return None
    top = evecs[:, :rank].to(matrix.dtype)
    other = top.t() @ side / s.to(matrix.dtype).unsqueeze(1)  # (rank, long)
    if project:
        bottom = evecs[:, rank:].to(matrix.dtype)
        rest = bottom @ (bottom.t() @ side)
    else:
        rest = torch.addmm(side, top * s.to(matrix.dtype), other, alpha=-1.0)
    if wide:
        return top, s, other, rest
    return other.t(), s, top.t(), rest.t()


def _subspace_size(rank: int, short: int) -> int:
    """Columns of the subspace iteration: twice the rank, at least 32 beyond it (measured on
    random-like spectra: with less oversampling the kept energy stalls below 0.999)."""
    return min(short, max(2 * rank, rank + 32))


def exact_cost(short: int, long: int, rank: int) -> float:
    """Multiply-adds of the exact (Gram) split of a ``short x long`` matrix at ``rank``: the
    lower Gram matrix, its float32 eigendecomposition, the long-side factor and the residual."""
    gram = (
        short * short * long * (_GRAM_BLOCK + short) / (2 * short)
        if short >= 2 * _GRAM_BLOCK
        else short * short * long
    )
    return gram + _EIGH_F32 * short**3 + 2 * rank * short * long


def step_cost(short: int, long: int, k: int) -> float:
    """Multiply-adds of one power step with ``k`` columns: two products with the weight, the
    k x k Ritz matrix, the QR and the float64 Ritz eigendecomposition."""
    return 2 * short * long * k + k * k * long + 2 * short * k * k + _EIGH_F64 * k**3


def _iterate(
    weight: Tensor, start: Tensor, rank: int, budget: float = math.inf
) -> tuple[Tensor, Tensor, Tensor] | None:
    """Subspace iteration from ``start`` (m x k) with Rayleigh-Ritz after every step, until
    the top-``rank`` Ritz energy rises by less than ``_TOLERANCE`` (relative); None if it has
    not converged after ``_MAX_STEPS`` power steps, the split is ill-conditioned, or it would
    overrun ``budget`` multiply-adds (the next step does not fit, or the energy's geometric
    rate of rise says convergence needs more steps than fit).

    Each step costs two products with the weight (``Z = W^T Q``, then ``Q = orth(W Z)``); the
    Ritz values come from the k x k matrix ``Z^T Z`` and the triplets from ``Q`` and ``Z``."""
    short, long = weight.shape
    per_step = step_cost(short, long, start.shape[1])
    spent = 0.0
    q = _orth(start)
    previous = 0.0
    rise = math.inf
    for step in range(_MAX_STEPS + 1):
        z = weight.t() @ q  # (n, k): B = Q^T W = Z^T
        evals, evecs = _eigh_desc(z.t() @ z)
        energy = float(evals[:rank].sum())
        if step > 0 and energy - previous <= _TOLERANCE * energy:
            s = evals[:rank].sqrt()
            if not _well_conditioned(s, weight.dtype):
                return None
            ub = evecs[:, :rank].to(weight.dtype)
            vh = (z @ ub).t() / s.to(weight.dtype).unsqueeze(1)
            return q @ ub, s, vh
        if step > 0:
            new_rise = energy - previous
            if 0 < new_rise < rise < math.inf:  # a geometric rise: the steps still needed
                ratio = new_rise / rise
                needed = math.log(_TOLERANCE * energy / new_rise) / math.log(ratio)
                if spent + max(1.0, needed) * per_step > budget:
                    return None
            rise = new_rise
        previous = energy
        spent += per_step
        if step == _MAX_STEPS or spent + per_step > budget:
            return None
        q = _orth(weight @ z)
    return None


def _oriented(wide: bool, found: tuple[Tensor, Tensor, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """Triplets found in the wide orientation (``W`` or ``W^T``) as triplets of ``W``."""
    u, s, vh = found
    return (u, s, vh) if wide else (vh.t(), s, u.t())


def _finish(
    weight: Tensor, found: tuple[Tensor, Tensor, Tensor]
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    u, s, vh = found
    u, vh = canonical_signs(u, vh)
    s = s.to(weight.dtype)
    return u, s, vh, torch.addmm(weight, u * s, vh, alpha=-1.0)


def choose_route(short: int, long: int, rank: int, warm: bool) -> str:
    """``"iterate"`` or ``"exact"``: the rule :func:`split_dense` (``warm=False``) and
    :func:`resplit` (``warm=True``) follow for a ``short x long`` side at ``rank``."""
    k = _subspace_size(rank, short)
    first_check = 2 * step_cost(short, long, k) + (0 if warm else short * long * k)
    fits = first_check <= _ITERATION_SHARE * exact_cost(short, long, rank)
    return "iterate" if 2 * k <= short and fits else "exact"


def _budget(short: int, long: int, rank: int, route: str) -> float:
    """The multiply-adds the iteration may spend: a share of the exact route's under the cost
    rule, no limit when the iteration is forced."""
    return math.inf if route == "iterate" else _ITERATION_SHARE * exact_cost(short, long, rank)


def _exact(weight: Tensor, rank: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The exact split: the Gram route, or a full SVD when that is ill-conditioned."""
    result = _top_from_gram(weight, rank) if min(weight.shape) > 1 else None
    if result is None:
        u64, s64, vh64 = _full_svd(weight, rank)
        u, s, vh = u64.to(weight.dtype), s64.to(weight.dtype), vh64.to(weight.dtype)
        u, vh = canonical_signs(u, vh)
        return u, s, vh, torch.addmm(weight, u * s, vh, alpha=-1.0)
    u, s64, vh, frozen = result
    u, vh = canonical_signs(u, vh)
    return u, s64.to(weight.dtype), vh, frozen


#: ``route`` values: the cost rule's choice, or one route forced (for tests and benchmarks).
ROUTES = ("auto", "iterate", "exact")


def _check_route(route: str) -> None:
    if route not in ROUTES:
        raise ValueError(f"route must be one of {ROUTES}, got {route!r}")


def split_dense(
    matrix: Tensor, rank: int, route: str = "auto"
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(u, s, vh, frozen)`` of a dense matrix at ``rank`` (see the module doc).

    ``u`` (m x r), ``s`` (r), ``vh`` (r x n) and ``frozen`` (m x n) are in the working dtype,
    with ``frozen = matrix - u diag(s) vh``. ``route="iterate"`` runs the subspace iteration
    wherever the subspace fits (without a cost budget; the exact split if it fails),
    ``"exact"`` the exact split.
    """
    _check_route(route)
    work = matrix.to(working_dtype(matrix.dtype))
    wide = work.shape[0] <= work.shape[1]
    side = work if wide else work.t()  # the iteration's subspace is on the shorter side
    short, long = side.shape
    k = _subspace_size(rank, short)
    budget = _budget(short, long, rank, route)
    if route == "auto":
        route = choose_route(short, long, rank, warm=False)
    if route == "iterate" and 2 * k <= short:
        g = torch.Generator(device=work.device).manual_seed(_SEED)
        omega = torch.randn(long, k, generator=g, device=work.device, dtype=work.dtype)
        found = _iterate(side, side @ omega, rank, budget - short * long * k)
        if found is not None:
            return _finish(work, _oriented(wide, found))
    return _exact(work, rank)


def resplit(
    u: Tensor, s: Tensor, vh: Tensor, frozen: Tensor, rank: int, route: str = "auto"
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(u, s, vh, frozen)`` at ``rank`` (below full rank, up or down) from a split at another
    (or the same) rank: subspace iteration started from the previous trainable directions
    (those with the largest ``s`` first), completed by range-finder directions of the frozen
    part (a training step can lift a frozen direction above a trainable one)."""
    dtype = working_dtype(u.dtype)
    u, s, vh, frozen = (t.to(dtype) for t in (u, s, vh, frozen))
    weight = torch.addmm(frozen, u * s, vh)
    wide = weight.shape[0] <= weight.shape[1]
    side, basis, rest = (weight, u, frozen) if wide else (weight.t(), vh.t(), frozen.t())
    short, long = side.shape
    k = _subspace_size(rank, short)
    budget = _budget(short, long, rank, route)
    if route == "auto":
        route = choose_route(short, long, rank, warm=True)
    if route == "iterate" and 2 * k <= short:
        order = torch.argsort(s, descending=True)[:k]
        parts = [basis[:, order]]
        if k > order.numel():
            g = torch.Generator(device=frozen.device).manual_seed(_SEED)
            omega = torch.randn(long, k - order.numel(), generator=g, device=u.device, dtype=dtype)
            parts.append(rest @ omega)
        found = _iterate(side, torch.cat(parts, dim=1), rank, budget)
        if found is not None:
            return _finish(weight, _oriented(wide, found))
    return _exact(weight, rank)


def reorthonormalized(u: Tensor, s: Tensor, vh: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:
    """The SVD of ``u diag(s) vh`` in its own factors (Cholesky of the r x r Gram matrices of u
    and vh, SVD of the r x r core: about 2 (m + n) r^2 multiply-adds), or None if the factors
    lost their rank. The product is unchanged up to rounding."""
    dtype = working_dtype(u.dtype)
    u, s, vh = (t.to(dtype) for t in (u, s, vh))
    try:
        lu = torch.linalg.cholesky((u.t() @ u).to(F64))
        lv = torch.linalg.cholesky((vh @ vh.t()).to(F64))
    except RuntimeError:  # torch.linalg.LinAlgError
        return None
    core = (lu.t() * s.to(F64)) @ lv  # Q_u^T T Q_v with Q_u = U Lu^-T, Q_v^T = Lv^-1 Vh
    x, sigma, yt = torch.linalg.svd(core)
    eye = torch.eye(core.shape[0], dtype=F64, device=core.device)
    left = torch.linalg.solve_triangular(lu.t(), x, upper=True)  # Lu^-T X
    right = yt @ torch.linalg.solve_triangular(lv, eye, upper=False)  # Y^T Lv^-1
    new_u, new_vh = canonical_signs(u @ left.to(dtype), right.to(dtype) @ vh)
    return new_u, sigma.to(dtype), new_vh
