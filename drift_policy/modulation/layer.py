"""The rank-modulated layer: a Conv1d, ConvTranspose1d or Linear whose weight is split by an
SVD into trainable top-r singular triplets and a frozen rest.

Below its full rank the layer holds

- ``u`` (m x r), ``s`` (r), ``vh`` (r x n): trainable parameters, the top-r singular triplets
  of the weight seen as a matrix (see :mod:`drift_policy.modulation.spec` for the view);
- ``w_frozen`` (m x n): a buffer, the rest of the weight, which holds the smallest singular
  values and never receives a gradient;
- ``bias``: the layer's own bias, unchanged and trainable;
- ``rank``: an int64 buffer, so that a state dict restores the layer at its rank.

The effective weight is ``w_frozen + u diag(s) vh``. At its full rank, min(m, n), the layer
holds an ordinary trainable ``weight`` instead and computes exactly what the plain layer
computes: every direction is trainable, so nothing is frozen and there is nothing to factor.

Changing the rank recomposes the effective weight, takes its SVD (in float64) and splits it
again; the output is preserved up to float rounding, no randomly initialised parameter appears,
and the factors are re-orthonormalised. New ``Parameter`` objects replace the old ones; the
returned :class:`Resplit` tells :func:`drift_policy.rebind_optimizer` what replaced what.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor, nn

from drift_policy.exceptions import DriftPolicyError, InvalidRankError
from drift_policy.modulation import paths
from drift_policy.modulation.adapted import AdaptedLayer
from drift_policy.modulation.cost_model import CostModel, default_cost_model
from drift_policy.modulation.spec import LayerSpec

PATH_CHOICES = ("auto", *paths.PATHS)


@dataclasses.dataclass
class Resplit:
    """What one layer's rank change replaced: ``old`` and ``new`` map parameter names
    (``"weight"`` or ``"u"``, ``"s"``, ``"vh"``) to the trainable tensors before and after. The
    old tensors keep their values, so optimizer state can be carried over."""

    layer: nn.Module
    name: str
    old_rank: int
    new_rank: int
    old: dict[str, nn.Parameter]
    new: dict[str, nn.Parameter]


def check_rank(rank: object, where: str) -> int:
    """``rank`` as an int >= 1, or InvalidRankError naming ``where`` and the value."""
    if isinstance(rank, bool) or not hasattr(rank, "__index__"):
        raise InvalidRankError(f"{where}: rank must be an integer, got {rank!r}")
    value = int(rank.__index__())  # type: ignore[attr-defined]
    if value < 1:
        raise InvalidRankError(f"{where}: rank must be >= 1, got {value}")
    return value


class RankModulated(AdaptedLayer):
    """A rank-modulated Conv1d / ConvTranspose1d / Linear (build with :meth:`from_layer`)."""

    def __init__(
        self,
        spec: LayerSpec,
        weight: nn.Parameter,
        bias: nn.Parameter | None,
        name: str = "",
    ) -> None:
        super().__init__()
        if tuple(weight.shape) != spec.weight_shape:
            raise DriftPolicyError(
                f"module {name!r}: weight shape {tuple(weight.shape)} does not match "
                f"{spec.weight_shape}"
            )
        self.spec = spec
        self.module_name = name
        #: "auto" (the cost model decides) or one of paths.PATHS, for tests and benchmarks.
        self.path = "auto"
        self.cost_model: CostModel | None = None
        self._choices: dict[tuple, str] = {}
        self._weight_cache: tuple[tuple, Tensor] | None = None
        self._install_dense(weight, bias)
        self.register_buffer("rank", torch.tensor(spec.max_rank, dtype=torch.int64))

    @classmethod
    def from_layer(cls, layer: nn.Module, name: str = "") -> RankModulated:
        """Wrap ``layer`` at full rank, keeping its own weight and bias Parameter objects (an
        optimizer built on the plain model stays valid)."""
        spec = LayerSpec.from_layer(layer, name)
        return cls(spec, layer.weight, layer.bias, name)

    # -- shape and rank -------------------------------------------------------------------

    @property
    def is_dense(self) -> bool:
        """True at full rank, where the layer holds an ordinary weight."""
        return "weight" in self._parameters

    def trainable_tensors(self) -> dict[str, nn.Parameter]:
        """The weight-side trainable parameters: ``{"weight"}`` or ``{"u", "s", "vh"}``."""
        names = ("weight",) if self.is_dense else ("u", "s", "vh")
        return {k: self._parameters[k] for k in names}  # type: ignore[misc]

    def trainable_count(self) -> int:
        """Trainable numbers: r (m + n + 1) below full rank, m n at full rank, plus the bias."""
        m, n = self.matrix_shape
        r = self.current_rank
        count = m * n if self.is_dense else r * (m + n + 1)
        return count + (self.bias.numel() if self.bias is not None else 0)

    # -- the weight -----------------------------------------------------------------------

    def effective_weight(self) -> Tensor:
        """The weight the layer computes with, shaped like the plain layer's weight."""
        if self.is_dense:
            return self.weight
        return paths.recompose(self.w_frozen, self.u, self.s, self.vh).view(self.spec.weight_shape)

    def _effective_matrix64(self) -> Tensor:
        with torch.no_grad():
            if self.is_dense:
                return self.weight.detach().reshape(self.matrix_shape).to(torch.float64)
            f64 = torch.float64
            return torch.addmm(
                self.w_frozen.to(f64), self.u.to(f64) * self.s.to(f64), self.vh.to(f64)
            )

    def _cached_weight(self) -> Tensor:
        """The effective weight without autograd, recomputed only when a factor changed."""
        tensors = (self.w_frozen, self.u, self.s, self.vh)
        # Versions count in-place updates (optimizer steps, load_state_dict); moves between
        # devices or dtypes go through _apply, which clears the cache.
        key = tuple((id(t), t._version) for t in tensors)
        if self._weight_cache is None or self._weight_cache[0] != key:
            with torch.no_grad():
                weight = paths.recompose(*tensors).view(self.spec.weight_shape)
            self._weight_cache = (key, weight)
        return self._weight_cache[1]

    def _invalidate(self) -> None:
        self._weight_cache = None
        self._choices.clear()

    def _apply(self, fn, recurse=True):  # type: ignore[no-untyped-def]
        self._invalidate()
        return super()._apply(fn, recurse)

    # -- installing tensors ---------------------------------------------------------------

    def _clear_tensors(self) -> nn.Parameter | None:
        bias = self._parameters.pop("bias", None)
        for key in ("weight", "u", "s", "vh"):
            self._parameters.pop(key, None)
        self._buffers.pop("w_frozen", None)
        return bias  # type: ignore[return-value]

    def _install_dense(self, weight: nn.Parameter, bias: nn.Parameter | None) -> None:
        self._clear_tensors()
        self.register_parameter("weight", weight)
        self.register_parameter("bias", bias)
        self._invalidate()

    def _install_factors(
        self,
        u: nn.Parameter,
        s: nn.Parameter,
        vh: nn.Parameter,
        w_frozen: Tensor,
        bias: nn.Parameter | None,
    ) -> None:
        # Canonical order (factors, then bias) keeps model.parameters() in the order that
        # rebind_optimizer produces, so optimizer state dicts line up after a restore. The
        # callers pass contiguous tensors (the decompositions return transposed views): a
        # checkpoint loads into contiguous tensors, and the same memory layout gives the same
        # floating-point results, so a resumed run trains bit for bit like an uninterrupted one.
        self._clear_tensors()
        for key, value in (("u", u), ("s", s), ("vh", vh), ("bias", bias)):
            self.register_parameter(key, value)
        self.register_buffer("w_frozen", w_frozen)
        self._invalidate()

    # -- changing the rank ----------------------------------------------------------------

    def set_rank(self, rank: int, force: bool = False) -> Resplit | None:
        """Re-split the current effective weight at ``min(rank, max_rank)``.

        Returns what was replaced, or None if nothing changed (the clipped rank is the current
        one and ``force`` is false, or the layer stays at full rank). ``force`` re-splits a
        factored layer even at an unchanged rank (re-orthonormalising its factors).
        """
        where = f"module {self.module_name!r}"
        target = min(check_rank(rank, where), self.max_rank)
        old_rank = self.current_rank
        if target == old_rank and (not force or self.is_dense):
            return None
        matrix = self._effective_matrix64()
        if not torch.isfinite(matrix).all():
            raise DriftPolicyError(f"{where}: the weight holds NaN or infinite values")
        old = self.trainable_tensors()
        requires_grad = all(p.requires_grad for p in old.values())
        dtype = next(iter(old.values())).dtype
        bias = self._clear_tensors()
        if target == self.max_rank:
            weight = matrix.to(dtype).view(self.spec.weight_shape)
            self._install_dense(nn.Parameter(weight, requires_grad), bias)
        else:
            u64, s64, vh64 = _top_singular_triplets(matrix, target)
            frozen = torch.addmm(matrix, u64 * s64, vh64, alpha=-1.0)
            self._install_factors(
                nn.Parameter(u64.to(dtype).contiguous(), requires_grad),
                nn.Parameter(s64.to(dtype).contiguous(), requires_grad),
                nn.Parameter(vh64.to(dtype).contiguous(), requires_grad),
                frozen.to(dtype).contiguous(),
                bias,
            )
        self.rank.fill_(target)
        return Resplit(self, self.module_name, old_rank, target, old, self.trainable_tensors())

    def reorthonormalize(self) -> Resplit | None:
        """Make ``u`` and ``vh`` orthonormal again without changing ``u diag(s) vh`` (QR of both
        factors, then an SVD of the small r x r core): the appendix's per-step QR variant.
        ``w_frozen`` is untouched. Returns the replacement, or None at full rank."""
        if self.is_dense:
            return None
        old = self.trainable_tensors()
        f64 = torch.float64
        with torch.no_grad():
            qu, ru = torch.linalg.qr(self.u.to(f64))
            qv, rv = torch.linalg.qr(self.vh.to(f64).t())
            core = (ru * self.s.to(f64)) @ rv.t()
            u64, s64, vh64 = _top_singular_triplets(core, core.shape[0])
            u64, vh64 = qu @ u64, vh64 @ qv.t()
        requires_grad = all(p.requires_grad for p in old.values())
        dtype = self.u.dtype
        frozen = self.w_frozen
        bias = self._clear_tensors()
        self._install_factors(
            nn.Parameter(u64.to(dtype).contiguous(), requires_grad),
            nn.Parameter(s64.to(dtype).contiguous(), requires_grad),
            nn.Parameter(vh64.to(dtype).contiguous(), requires_grad),
            frozen,
            bias,
        )
        rank = self.current_rank
        return Resplit(self, self.module_name, rank, rank, old, self.trainable_tensors())

    # -- checkpoints ----------------------------------------------------------------------

    def _load_from_state_dict(  # type: ignore[no-untyped-def]
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
    ):
        """Reshape to the checkpoint's rank before the ordinary loading copies values in."""
        key = prefix + "rank"
        if key in state_dict:
            rank = int(state_dict[key])
            if not 1 <= rank <= self.max_rank:
                errors.append(
                    f"{key}: rank {rank} is outside 1..{self.max_rank} of module "
                    f"{self.module_name!r}"
                )
                return
            self._reshape_for(rank, state_dict, prefix)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
        )

    def _reshape_for(self, rank: int, state_dict: dict, prefix: str) -> None:
        m, n = self.matrix_shape
        dense = rank == self.max_rank
        needed = ("weight",) if dense else ("u", "s", "vh", "w_frozen")
        if not all(prefix + k in state_dict for k in needed):
            return  # leave the layer as is; the missing keys are reported by the loader
        if dense == self.is_dense and rank == self.current_rank:
            return  # same shapes: load into the existing Parameter objects
        ref = next(iter(self.trainable_tensors().values()))
        requires_grad = ref.requires_grad
        like = {"dtype": ref.dtype, "device": ref.device}
        bias = self._clear_tensors()
        if dense:
            weight = torch.zeros(self.spec.weight_shape, **like)
            self._install_dense(nn.Parameter(weight, requires_grad), bias)
        else:
            self._install_factors(
                nn.Parameter(torch.zeros(m, rank, **like), requires_grad),
                nn.Parameter(torch.zeros(rank, **like), requires_grad),
                nn.Parameter(torch.zeros(rank, n, **like), requires_grad),
                torch.zeros(m, n, **like),
                bias,
            )
        self.rank.fill_(rank)

    # -- computing ------------------------------------------------------------------------

    def _output_padding(self, x: Tensor, output_size: list[int] | None) -> int | None:
        if output_size is None:
            return None
        if self.spec.kind != "conv_transpose1d":
            raise TypeError(
                f"module {self.module_name!r}: output_size is only accepted by ConvTranspose1d"
            )
        spec = self.spec
        padding = [int(spec.padding)] if not isinstance(spec.padding, str) else [0]
        (pad,) = nn.ConvTranspose1d._output_padding(
            self,  # type: ignore[arg-type]
            x,
            list(output_size),
            [spec.stride],
            padding,
            [spec.kernel_size],
            1,
            [spec.dilation],
        )
        return int(pad)

    def choose_path(self, x: Tensor) -> str:
        """The training path for input ``x``: ``self.path`` or the cost model's choice."""
        if self.path != "auto":
            return self.path
        needs_dx = x.requires_grad
        key = (tuple(x.shape), needs_dx, x.device.type)
        choice = self._choices.get(key)
        if choice is None:
            model = self.cost_model or default_cost_model(x.device.type)
            choice = model.choose(self.spec, self.current_rank, tuple(x.shape), needs_dx)
            self._choices[key] = choice
        return choice

    def forward(self, x: Tensor, output_size: list[int] | None = None) -> Tensor:
        output_padding = self._output_padding(x, output_size)
        spec = self.spec
        if self.is_dense:
            if self.weight.requires_grad and torch.is_grad_enabled():
                return spec.dense(x, self.weight, self.bias, output_padding)
            return paths.frozen_dense(spec, x, self.weight, self.bias, output_padding)
        factors_need_grad = torch.is_grad_enabled() and (
            self.u.requires_grad or self.s.requires_grad or self.vh.requires_grad
        )
        if not factors_need_grad:
            weight = self._cached_weight()
            return paths.frozen_dense(spec, x, weight, self.bias, output_padding)
        compute = paths.COMPUTE[self.choose_path(x)]
        factors = paths.Factors(self.w_frozen, self.u, self.s, self.vh)
        return compute(spec, x, factors, self.bias, output_padding)

    # -- back to a plain layer ------------------------------------------------------------

    def to_plain(self) -> nn.Module:
        """An ordinary layer with the effective weight (the same Parameter at full rank) and
        the same bias Parameter."""
        spec = self.spec
        if self.is_dense:
            weight = self.weight
        else:
            with torch.no_grad():
                weight = nn.Parameter(
                    self.effective_weight().detach().clone(), self.u.requires_grad
                )
        return spec.build(weight, self.bias, self.training)

    def extra_repr(self) -> str:
        m, n = self.matrix_shape
        return f"{self.spec.describe()}, matrix={m}x{n}, rank={self.current_rank}/{self.max_rank}"


#: Below this ratio s_r / s_1 the Gram-matrix route loses accuracy; a full SVD is used instead.
_GRAM_MIN_RATIO = 1e-4


def _top_singular_triplets(matrix: Tensor, rank: int) -> tuple[Tensor, Tensor, Tensor]:
    """Top-``rank`` singular triplets of a float64 matrix, with a canonical sign (the largest
    entry of each left vector positive) so that re-splitting is deterministic.

    Only the top triplets are needed, so they come from the eigendecomposition of the smaller
    Gram matrix (``W W^T`` or ``W^T W``), which is several times faster than a full SVD (3.3 s
    against about 0.4 s for a 1024 x 5120 matrix on one CPU thread). In float64 this is
    accurate to about 1e-8 relative while s_r / s_1 >= 1e-4; for worse-conditioned splits a
    full SVD is taken. (The frozen part is computed as the exact residual either way.)
    """
    m, n = matrix.shape
    u = s = vh = None
    if min(m, n) > 1:
        wide = m <= n
        gram = matrix @ matrix.t() if wide else matrix.t() @ matrix
        evals, evecs = torch.linalg.eigh(gram)
        top = evals.flip(0)[:rank].clamp_min(0.0).sqrt()
        vecs = evecs.flip(1)[:, :rank]
        if top[-1] >= _GRAM_MIN_RATIO * top[0] and top[0] > 0:
            if wide:
                u, s, vh = vecs, top, (vecs.t() @ matrix) / top.unsqueeze(1)
            else:
                u, s, vh = (matrix @ vecs) / top, top, vecs.t()
    if u is None or s is None or vh is None:
        u, s, vh = torch.linalg.svd(matrix, full_matrices=False)
        u, s, vh = u[:, :rank], s[:rank], vh[:rank]
    pivot = u.abs().argmax(dim=0)
    signs = torch.sign(u[pivot, torch.arange(rank, device=u.device)])
    signs[signs == 0] = 1.0
    return u * signs, s.clone(), vh * signs.unsqueeze(1)
