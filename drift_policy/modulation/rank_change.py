"""A rank change of one rank-modulated layer: what it computes and what it guarantees.

A layer's weight matrix W (m x n, the view of :mod:`drift_policy.adapted.spec`) is held either
dense, at its full rank min(m, n), or factored as ``W = F + U diag(s) Vh`` with trainable
``U`` (m x r), ``s`` (r), ``Vh`` (r x n) and a frozen ``F`` (m x n). A rank change computes the
layer's tensors at a new rank from the ones it holds (:meth:`RankChange.from_dense`,
:meth:`RankChange.from_factors`, :meth:`RankChange.reorthonormalized`; the numerics are in
:mod:`drift_policy.modulation.svd`) and returns them as one :class:`RankChange`, together with
the linear maps that carry an optimizer's moments from the old trainable tensors to the new
ones (:meth:`RankChange.carry_first`, :meth:`RankChange.carry_second`).

The contract of a :class:`RankChange`:

1. Ranks. ``1 <= old_rank, new_rank <= min(m, n)``; the weight is dense exactly at full rank,
   and every factor has the shape its rank gives (checked when the record is built). A rank
   that is not an integer in range raises :class:`~drift_policy.InvalidRankError` naming it.
2. Output kept. The new effective weight (``weight``, or ``frozen + U' diag(s') Vh'``) equals
   the old one up to float rounding: the frozen part is the exact residual, and nothing random
   enters the model.
3. Energy kept. The new trainable part holds at least 0.999 of the exact top-``new_rank``
   spectral energy of W, ``sum(sigma_i^2, i <= r)``; ``U'`` and ``Vh'`` are orthonormal, with a
   canonical sign per triplet, so the same weight always gives the same factors (data-parallel
   replicas stay in step).
4. First moments (averages of gradients: Adam's ``exp_avg``, SGD's momentum) are carried
   linearly: exactly from a dense weight to factors; from factors to factors exactly for the
   directions that were trainable before, while a direction that was frozen before has no
   history and starts at zero; back to a dense weight as the smallest weight gradient whose
   factor gradients are the factor moments.
5. Second moments (averages of squared gradients) are carried through the same maps with
   squared coefficients: exact when the change only permutes directions or flips their signs,
   the usual diagonal (independent-entries) approximation otherwise. Flooring Adam's ``v``
   against ``m^2`` is the optimizer's business (:mod:`drift_policy.optim.rebind`).

Clauses 2 and 4 meet on the longer side of W: every route makes the new long-side factor from
W and the new short-side factor (``Vh' = diag(1/s') U'^T W`` for a wide W), so its moment is
the old trainable part's share, a product along the short side only; the frozen part's share
has no history (:class:`drift_policy.optim.transport.MomentMap`).
"""

from __future__ import annotations

import dataclasses
import functools

import torch
from torch import Tensor

from drift_policy.adapted.layer import check_rank
from drift_policy.exceptions import DriftPolicyError, InvalidRankError
from drift_policy.modulation import svd
from drift_policy.optim.transport import MomentMap, Moments, compute_dtype

#: ``(U, s, Vh)``: a layer's trainable factors.
Factors = tuple[Tensor, Tensor, Tensor]

__all__ = ["Factors", "RankChange"]


def _target(rank: object, shape: tuple[int, int], where: str, dense_allowed: bool) -> int:
    """``rank`` checked against a weight of ``shape`` (InvalidRankError naming it)."""
    value = check_rank(rank, where)
    top = min(shape)
    if value > top or (value == top and not dense_allowed):
        limit = top if dense_allowed else top - 1
        raise InvalidRankError(
            f"{where}: rank {value} is outside 1..{limit} for a {shape[0]}x{shape[1]} weight"
            + ("" if dense_allowed else " held dense (at its full rank it stays dense)")
        )
    return value


def _cast(tensors: tuple[Tensor, ...], dtype: torch.dtype) -> tuple[Tensor, ...]:
    """The tensors as a layer installs them: in its parameters' dtype, contiguous (a
    checkpoint loads into contiguous tensors; the same layout gives the same float results)."""
    return tuple(t.to(dtype).contiguous() for t in tensors)


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class RankChange:
    """One layer's rank change: the tensors at ``new_rank`` and the maps that carry optimizer
    moments onto them (the module doc states the contract).

    ``old`` and ``new`` are the trainable factors ``(U, s, Vh)`` before and after, None for a
    dense weight; after the change the layer holds ``new`` and ``frozen``, or ``weight`` (an
    m x n matrix) at full rank. Build it with :meth:`from_dense`, :meth:`from_factors` or
    :meth:`reorthonormalized`.
    """

    matrix_shape: tuple[int, int]
    old_rank: int
    new_rank: int
    old: Factors | None
    new: Factors | None
    frozen: Tensor | None = None
    weight: Tensor | None = None

    def __post_init__(self) -> None:
        m, n = self.matrix_shape
        top = min(m, n)
        for label in ("old_rank", "new_rank"):
            value = getattr(self, label)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= top:
                raise InvalidRankError(
                    f"RankChange: {label} must be an int in 1..{top} for a {m}x{n} weight, "
                    f"got {value!r}"
                )
        sides = (("old", self.old_rank, self.old), ("new", self.new_rank, self.new))
        for label, rank, factors in sides:
            if (factors is None) != (rank == top):
                raise DriftPolicyError(
                    f"RankChange: {label} rank {rank} of {top} needs "
                    + ("a dense weight (None)" if rank == top else "factors (U, s, Vh)")
                )
            if factors is not None:
                shapes = tuple(tuple(t.shape) for t in factors)
                if shapes != ((m, rank), (rank,), (rank, n)):
                    raise DriftPolicyError(
                        f"RankChange: {label} factors have shapes {shapes}, rank {rank} of a "
                        f"{m}x{n} weight needs {((m, rank), (rank,), (rank, n))}"
                    )
        if self.old is None and self.new is None:
            raise DriftPolicyError("RankChange: a dense weight stays dense; nothing changes")
        held, other = ("frozen", "weight") if self.new is not None else ("weight", "frozen")
        if getattr(self, held) is None or tuple(getattr(self, held).shape) != (m, n):
            raise DriftPolicyError(f"RankChange: new rank {self.new_rank} needs {held} ({m}, {n})")
        if getattr(self, other) is not None:
            raise DriftPolicyError(f"RankChange: new rank {self.new_rank} holds no {other}")

    # -- the computation ----------------------------------------------------------------------

    @classmethod
    def from_dense(
        cls,
        weight: Tensor,
        rank: int,
        dtype: torch.dtype | None = None,
        where: str = "RankChange",
    ) -> RankChange:
        """Split a dense weight matrix (m x n) at ``rank`` (below its full rank): subspace
        iteration from a fixed-seed range finder, or the exact split at high ranks. The new
        tensors are in ``dtype`` (default: the weight's)."""
        shape = (int(weight.shape[0]), int(weight.shape[1]))
        target = _target(rank, shape, where, dense_allowed=False)
        parts = svd.split_dense(weight, target)
        u, s, vh, frozen = _cast(parts, weight.dtype if dtype is None else dtype)
        return cls(shape, min(shape), target, None, (u, s, vh), frozen=frozen)

    @classmethod
    def from_factors(
        cls,
        u: Tensor,
        s: Tensor,
        vh: Tensor,
        frozen: Tensor,
        rank: int,
        where: str = "RankChange",
    ) -> RankChange:
        """A factored weight ``frozen + u diag(s) vh`` at ``rank``, up, down or unchanged (a
        fresh split); at full rank the dense weight."""
        shape = (int(frozen.shape[0]), int(frozen.shape[1]))
        target = _target(rank, shape, where, dense_allowed=True)
        old = (u, s, vh)
        if target == min(shape):
            weight = torch.addmm(frozen, u * s, vh).contiguous()
            return cls(shape, u.shape[1], target, old, None, weight=weight)
        parts = _cast(svd.resplit(u, s, vh, frozen, target), u.dtype)
        return cls(shape, u.shape[1], target, old, parts[:3], frozen=parts[3])  # type: ignore[arg-type]

    @classmethod
    def reorthonormalized(
        cls, u: Tensor, s: Tensor, vh: Tensor, frozen: Tensor, where: str = "RankChange"
    ) -> RankChange:
        """The same rank and the same ``u diag(s) vh``, with orthonormal ``u`` and ``vh``
        again (the SVD of the trainable part in its own factors); ``frozen`` is kept."""
        found = svd.reorthonormalized(u, s, vh)
        if found is None:
            raise DriftPolicyError(
                f"{where}: the factors lost their rank; re-split with set_rank(..., force=True)"
            )
        new = _cast(found, u.dtype)
        (frozen,) = _cast((frozen,), u.dtype)
        shape = (int(frozen.shape[0]), int(frozen.shape[1]))
        return cls(shape, u.shape[1], u.shape[1], (u, s, vh), new, frozen=frozen)  # type: ignore[arg-type]

    # -- the moments ------------------------------------------------------------------------

    @property
    def dtype(self) -> torch.dtype:
        """The dtype the moment maps run in (:func:`~drift_policy.optim.transport.compute_dtype`
        of the layer's tensors)."""
        factors = self.old if self.old is not None else self.new
        assert factors is not None
        return compute_dtype(factors[0].dtype)

    @functools.cached_property
    def moment_map(self) -> MomentMap:
        """The linear maps of clauses 4 and 5 (built on first use: a rank change without an
        optimizer state to carry never pays for them)."""

        def factors(found: Factors | None) -> Factors | None:
            if found is None:
                return None
            return tuple(t.detach().to(self.dtype) for t in found)  # type: ignore[return-value]

        return MomentMap(factors(self.old), factors(self.new))

    def _inputs(self, moments: Moments) -> Moments:
        expected = {"weight"} if self.old is None else {"u", "s", "vh"}
        if set(moments) != expected:
            raise DriftPolicyError(
                f"RankChange: moments for {sorted(expected)} expected, got {sorted(moments)}"
            )
        m = self.matrix_shape[0]
        out = {k: v.detach().to(self.dtype) for k, v in moments.items()}
        if "weight" in out:
            out["weight"] = out["weight"].reshape(m, -1)
        return out

    def carry_first(self, moments: Moments) -> Moments:
        """First moments of the old trainable tensors (``{"weight"}`` or ``{"u", "s", "vh"}``,
        any dtype; a weight in its layer shape or as a matrix) as moments of the new ones, in
        :attr:`dtype` (a new weight as an m x n matrix): clause 4."""
        return self.moment_map.linear(self._inputs(moments))

    def carry_second(self, moments: Moments) -> Moments:
        """Second moments, as :meth:`carry_first` takes them: clause 5."""
        return self.moment_map.quadratic(self._inputs(moments))

    def __repr__(self) -> str:
        m, n = self.matrix_shape
        return f"RankChange({m}x{n}, rank {self.old_rank} -> {self.new_rank})"
