"""The linear maps that carry gradient statistics (optimizer moments) across a re-split of one
layer: the numerics behind clauses 4 and 5 of the contract of
:class:`~drift_policy.modulation.rank_change.RankChange`, which builds them.

A layer's trainable tensors are either the dense weight matrix ``W`` or the factors
``(U, s, Vh)`` of its trainable part. A weight-space gradient ``G`` maps to factor gradients as

    g_U = G Vh^T diag(s),   g_s = diag(U^T G Vh^T),   g_Vh = diag(s) U^T G.

First moments (Adam's ``exp_avg``, SGD's ``momentum_buffer``) are averages of gradients, hence
linear in ``G``: they are carried by expressing the new factors in the old ones
(``Vh'^T ~ Vh^T A`` and ``U' ~ U B``) or, from a dense weight, exactly. On the shorter side
(``U`` for a wide weight, m <= n) the coefficients are the least-squares fit. On the longer side
the new factor is made from the weight (``Vh' = diag(1/s') U'^T W``, see
:mod:`drift_policy.modulation.svd`), and its coefficient is that of the old trainable part
``T = U diag(s) Vh`` in it: ``T^T U' diag(1/s') = Vh^T A`` with ``A = diag(s) U^T U'
diag(1/s')``, a product along the short side only (the least-squares fit on the long side cost
two products of r x n matrices, which at the paper's size were half of a rank change). The
rest of ``Vh'``, ``F^T U' diag(1/s')`` for the frozen part ``F``, has no history and starts at
zero. A tall weight (m > n) is the mirror image: ``Vh`` is fitted, ``U`` carried. From a dense
weight to factors this is exact; from factors to factors it is exact for
directions that were trainable before (a rank decrease right after a split, a
re-orthonormalisation); a direction that was frozen before has no history and starts at zero.
Back to a dense weight, the smallest ``G`` consistent with the factor moments is used.

Second moments (``exp_avg_sq``) are averages of squared gradients; they are carried through the
same maps with squared coefficients, which is exact when the map only permutes or flips signs
of directions and is the usual diagonal (independent-entries) approximation otherwise.
:func:`floor_second_moment` then keeps Adam's bias-corrected ``v`` at least ``m^2``, so no
carried element can take a step larger than a fresh Adam step (``lr`` per element).
"""

from __future__ import annotations

import torch
from torch import Tensor

#: (U, s, Vh) of a layer's trainable part, in the compute dtype; None stands for a dense
#: trainable weight.
TrainableFactors = tuple[Tensor, Tensor, Tensor]
Moments = dict[str, Tensor]
F64 = torch.float64
#: The normal equations are used when the column-scaled Gram matrix C of the old factors has
#: ||C - I||_F below this: then cond(C) <= (1 + 0.5) / (1 - 0.5) = 3, and solving through C
#: loses at most about one decimal digit. Factors further from orthogonal take the SVD route.
_GRAM_DEPARTURE = 0.5


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype the maps run in: float64 for float64 tensors, float32 otherwise."""
    return F64 if dtype == F64 else torch.float32


def _safe_inverse(s: Tensor) -> Tensor:
    """1 / s, with 0 where s is (numerically) zero: such directions carry no history."""
    tiny = torch.finfo(s.dtype).eps * max(float(s.abs().max()), 1.0)
    return torch.where(s.abs() > tiny, 1.0 / s, torch.zeros_like(s))


def _gram_inverse(basis: Tensor) -> Tensor | None:
    """``(B^T B)^-1`` in float64 for a tall ``basis`` B (m x r) of near-orthogonal columns
    (trained factors that started orthonormal), or None when its Gram matrix is not provably
    well conditioned. The r x r Gram matrix costs ``r^2 m`` multiply-adds in the basis's dtype;
    its Cholesky factor and inverse are r x r problems in float64."""
    gram = (basis.t() @ basis).to(F64)
    scale = gram.diagonal().clamp_min(torch.finfo(F64).tiny).rsqrt()  # D: unit columns B D
    unit = gram * scale.unsqueeze(0) * scale.unsqueeze(1)  # C = D G D
    eye = torch.eye(unit.shape[0], dtype=F64, device=unit.device)
    if not float(torch.linalg.matrix_norm(unit - eye)) < _GRAM_DEPARTURE:
        return None
    factor, info = torch.linalg.cholesky_ex(unit)
    if int(info) != 0:
        return None
    return torch.cholesky_inverse(factor) * scale.unsqueeze(0) * scale.unsqueeze(1)  # D C^-1 D


def least_squares(basis: Tensor, target: Tensor, cross: Tensor | None = None) -> Tensor:
    """``X`` minimising ``||basis X - target||`` (``pinv(basis) @ target``) for a tall basis
    of full column rank: normal equations when :func:`_gram_inverse` allows, else the SVD
    pseudo-inverse in float64. ``cross`` is ``basis.T @ target`` if the caller has it."""
    inverse = _gram_inverse(basis)
    if inverse is None:
        return (torch.linalg.pinv(basis.to(F64)) @ target.to(F64)).to(basis.dtype)
    return inverse.to(basis.dtype) @ (basis.t() @ target if cross is None else cross)


def pseudo_inverse(basis: Tensor) -> Tensor:
    """``pinv(basis)`` (r x m) of a tall matrix of full column rank (m x r), as
    :func:`least_squares` computes it."""
    inverse = _gram_inverse(basis)
    if inverse is None:
        return torch.linalg.pinv(basis.to(F64)).to(basis.dtype)
    return inverse.to(basis.dtype) @ basis.t()


class MomentMap:
    """Maps the moments of one layer's old trainable tensors (``{"weight": W-shaped (m, n)}``
    or ``{"u", "s", "vh"}``) to moments of its new ones. The factors and moments come in one
    compute dtype (:func:`compute_dtype`); the small r x r systems are solved in float64."""

    def __init__(self, old: TrainableFactors | None, new: TrainableFactors | None) -> None:
        if old is None and new is None:
            raise ValueError("MomentMap: a dense layer stays dense; nothing to map")
        self.old, self.new = old, new
        if old is not None and new is not None:
            u, s, vh = old
            u2, s2, vh2 = new
            inv2 = _safe_inverse(s2)
            if u.shape[0] <= vh.shape[1]:  # wide: U is the short side
                cross = u.t() @ u2
                self.b = least_squares(u, u2, cross)  # U' ~ U B
                self.a = s.unsqueeze(1) * cross * inv2  # Vh'^T ~ T^T U' / s'
            else:
                cross = vh @ vh2.t()
                self.a = least_squares(vh.t(), vh2.t(), cross)  # Vh'^T ~ Vh^T A
                self.b = s.unsqueeze(1) * cross * inv2  # U' ~ T Vh'^T / s'
            inv = _safe_inverse(s)
            self.coef_u = inv.unsqueeze(1) * self.a * s2  # g_U' = g_U coef_u
            self.coef_vh = (inv.unsqueeze(1) * self.b * s2).t()  # g_Vh' = coef_vh g_Vh
        elif old is not None:
            u, s, vh = old
            self.inv = _safe_inverse(s)
            self.u_dual = pseudo_inverse(u).t()  # U^T u_dual = I
            self.vh_dual = pseudo_inverse(vh.t())  # vh_dual Vh^T = I

    def linear(self, first: Moments) -> Moments:
        """Carry a first moment (anything that averages gradients)."""
        if self.old is None:
            assert self.new is not None
            u2, s2, vh2 = self.new
            g = first["weight"]
            ug = u2.t() @ g
            return {"u": g @ vh2.t() * s2, "s": (ug * vh2).sum(1), "vh": s2.unsqueeze(1) * ug}
        u, s, vh = self.old
        if self.new is None:
            left = self.inv.unsqueeze(1) * first["vh"]  # U^T G   (r x n)
            right = first["u"] * self.inv  # G Vh^T  (m x r)
            correction = self.u_dual @ (u.t() @ right) @ self.vh_dual
            return {"weight": self.u_dual @ left + right @ self.vh_dual - correction}
        inv = _safe_inverse(s)
        # K = U^T G Vh^T from the factor moment of the shorter side (r^2 min(m, n)
        # multiply-adds; either side gives K when the moments come from one G), its diagonal
        # from the moment of s.
        if u.shape[0] <= vh.shape[1]:
            k = (u.t() @ first["u"]) * inv
        else:
            k = inv.unsqueeze(1) * (first["vh"] @ vh.t())
        k = k - torch.diag(torch.diagonal(k)) + torch.diag(first["s"])
        return {
            "u": first["u"] @ self.coef_u,
            "s": ((self.b.t() @ k) * self.a.t()).sum(1),
            "vh": self.coef_vh @ first["vh"],
        }

    def quadratic(self, second: Moments) -> Moments:
        """Carry a second moment (anything that averages squared gradients)."""
        if self.old is None:
            assert self.new is not None
            u2, s2, vh2 = self.new
            q = second["weight"]
            u2sq, vh2sq, s2sq = u2.square(), vh2.square(), s2.square()
            uq = u2sq.t() @ q
            return {"u": q @ vh2sq.t() * s2sq, "s": (uq * vh2sq).sum(1), "vh": s2sq[:, None] * uq}
        if self.new is None:
            inv2 = self.inv.square()
            q_left = inv2.unsqueeze(1) * second["vh"]
            q_right = second["u"] * inv2
            return {"weight": self.u_dual.square() @ q_left + q_right @ self.vh_dual.square()}
        return {
            "u": second["u"] @ self.coef_u.square(),
            "s": (self.b.square() * self.a.square()).t() @ second["s"],
            "vh": self.coef_vh.square() @ second["vh"],
        }


def floor_second_moment(
    first: Tensor, second: Tensor, step: float, betas: tuple[float, float]
) -> Tensor:
    """``second`` raised where needed so that Adam's bias-corrected ``v >= m^2`` (in place:
    ``second`` is a carried moment this module made)."""
    beta1, beta2 = betas
    second = second.clamp_min_(0.0)
    if step <= 0:
        return second
    scale = (1.0 - beta2**step) / (1.0 - beta1**step) ** 2
    return torch.maximum(second, first.square().mul_(scale), out=second)
