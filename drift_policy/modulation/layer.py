"""The rank-modulated layer: a Conv1d, ConvTranspose1d or Linear whose weight is split by an
SVD into trainable top-r singular triplets and a frozen rest.

Below its full rank the layer holds

- ``u`` (m x r), ``s`` (r), ``vh`` (r x n): trainable parameters, the top-r singular triplets
  of the weight seen as a matrix (see :mod:`drift_policy.adapted.spec` for the view);
- ``w_frozen`` (m x n): a buffer, the rest of the weight, which holds the smallest singular
  values and never receives a gradient;
- ``bias``: the layer's own bias, unchanged and trainable;
- ``rank``: an int64 buffer, so that a state dict restores the layer at its rank.

The effective weight is ``w_frozen + u diag(s) vh``. At its full rank, min(m, n), the layer
holds an ordinary trainable ``weight`` instead and computes exactly what the plain layer
computes: every direction is trainable, so nothing is frozen and there is nothing to factor.

Changing the rank splits again (a :class:`~drift_policy.modulation.rank_change.RankChange`,
whose contract says what is kept): the frozen part is the exact residual, so the output is
preserved up to float rounding, no randomly initialised parameter appears, and the factors are
re-orthonormalised. New ``Parameter`` objects replace the old ones; the returned
:class:`~drift_policy.Replacement` tells :func:`drift_policy.rebind_optimizer` what replaced
what, and carries the rank change whose maps move the optimizer's moments.

Every forward pass computes from the tensors as they are (no cached weight), so any way of
updating them (any optimizer, ``p.data`` writes, ``load_state_dict``,
``vector_to_parameters``) is seen by the next call, in any grad mode.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from drift_policy.adapted.functional import frozen_dense
from drift_policy.adapted.layer import AdaptedLayer, Replacement, check_rank
from drift_policy.adapted.spec import LayerSpec
from drift_policy.exceptions import DriftPolicyError
from drift_policy.modulation import paths, svd
from drift_policy.modulation.rank_change import RankChange

#: ``path`` values: "auto" (the rule of :func:`paths.choose`) or a forced training path.
PATH_CHOICES = ("auto", *paths.PATHS)

__all__ = ["PATH_CHOICES", "RankModulated"]


def _all_finite(tensor: Tensor) -> bool:
    """No NaN or infinity in ``tensor``: its minimum and maximum (which propagate NaN) are
    finite. Two reductions, without the boolean copy of ``isfinite(t).all()`` (15x faster on
    a 2048 x 10240 weight)."""
    if tensor.numel() == 0:
        return True
    low, high = torch.aminmax(tensor.detach())
    return bool(torch.isfinite(low) & torch.isfinite(high))


class RankModulated(AdaptedLayer):
    """A rank-modulated Conv1d / ConvTranspose1d / Linear (build with :meth:`from_layer`).

    Below full rank its state dict holds ``u``, ``s``, ``vh``, ``w_frozen``, ``bias``, ``rank``
    and the effective weight as ``weight``, for plain loaders (see :class:`AdaptedLayer`)."""

    own_weight_keys = ("u", "s", "vh", "w_frozen")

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
        #: "auto" (the multiply-add rule) or one of paths.PATHS, for tests and benchmarks.
        self.path = "auto"
        # Path choices by (input shape, input needs grad, rank, factor grads): a pure function
        # of its key (a rule, no timing), kept only to skip recomputing it.
        self._choices: dict[tuple, str | bool] = {}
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
        """The weight the layer computes with, shaped like the plain layer's weight
        (differentiable in the factors)."""
        if self.is_dense:
            return self.weight
        return self._compose(self.u, self.s, self.vh, self.w_frozen)

    def _compose(self, u: Tensor, s: Tensor, vh: Tensor, frozen: Tensor) -> Tensor:
        """``frozen + u diag(s) vh`` in the plain layer's weight shape."""
        return torch.addmm(frozen, u * s, vh).view(self.spec.weight_shape)

    def weight_terms(self) -> tuple[Tensor, Tensor, Tensor, float] | None:
        """``(w_frozen, u * s, vh, 1.0)``, or None at full rank."""
        if self.is_dense:
            return None
        return self.w_frozen, self.u * self.s, self.vh, 1.0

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
        # callers pass contiguous tensors: a checkpoint loads into contiguous tensors, and the
        # same memory layout gives the same floating-point results, so a resumed run trains bit
        # for bit like an uninterrupted one.
        self._clear_tensors()
        for key, value in (("u", u), ("s", s), ("vh", vh), ("bias", bias)):
            self.register_parameter(key, value)
        self.register_buffer("w_frozen", w_frozen)

    def _install(self, change: RankChange, requires_grad: bool) -> None:
        """Hold the tensors of ``change`` (new Parameter objects; the bias stays)."""
        bias = self._clear_tensors()
        if change.new is None:
            assert change.weight is not None
            weight = nn.Parameter(change.weight.view(self.spec.weight_shape), requires_grad)
            self._install_dense(weight, bias)
        else:
            assert change.frozen is not None
            u, s, vh = (nn.Parameter(t, requires_grad) for t in change.new)
            self._install_factors(u, s, vh, change.frozen, bias)
        self.rank.fill_(change.new_rank)

    # -- changing the rank ----------------------------------------------------------------

    def _check_finite(self, where: str) -> None:
        tensors = [*self.trainable_tensors().values(), *self._buffers.values()]
        if not all(_all_finite(t) for t in tensors if t.is_floating_point()):
            raise DriftPolicyError(f"{where}: the weight holds NaN or infinite values")

    def set_rank(self, rank: int, force: bool = False) -> Replacement | None:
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
        self._check_finite(where)
        old = self.trainable_tensors()
        requires_grad = all(p.requires_grad for p in old.values())
        # Outside any inference_mode the caller is in: the new tensors must be usable by
        # autograd later.
        with torch.no_grad(), torch.inference_mode(False):
            if self.is_dense:
                matrix = self.weight.detach().reshape(self.matrix_shape)
                change = RankChange.from_dense(matrix, target, where=where)
            else:
                u, s, vh = (t.detach() for t in (self.u, self.s, self.vh))
                change = RankChange.from_factors(u, s, vh, self.w_frozen, target, where=where)
            self._install(change, requires_grad)
        new = self.trainable_tensors()
        return Replacement(self, self.module_name, old_rank, target, old, new, change)

    def reorthonormalize(self) -> Replacement | None:
        """Make ``u`` and ``vh`` orthonormal again without changing ``u diag(s) vh`` (the small
        SVD of the trainable part, as at a rank change): the appendix's per-step QR variant.
        ``w_frozen`` is untouched. Returns the replacement, or None at full rank."""
        if self.is_dense:
            return None
        old = self.trainable_tensors()
        requires_grad = all(p.requires_grad for p in old.values())
        rank = self.current_rank
        with torch.no_grad(), torch.inference_mode(False):
            u, s, vh = (t.detach() for t in (self.u, self.s, self.vh))
            where = f"module {self.module_name!r}"
            change = RankChange.reorthonormalized(u, s, vh, self.w_frozen, where=where)
            self._install(change, requires_grad)
        new = self.trainable_tensors()
        return Replacement(self, self.module_name, rank, rank, old, new, change)

    # -- checkpoints ----------------------------------------------------------------------

    def _load_from_state_dict(  # type: ignore[no-untyped-def]
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
    ):
        """Reshape to the checkpoint's rank before the ordinary loading copies values in; a
        plain layer's checkpoint (``weight``, no ``rank``) is split at the current rank.

        ``state_dict`` is the loader's own filtered copy for this module, so entries can be
        rewritten here."""
        self._take_saved_weight(state_dict, prefix, errors)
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
        elif (
            prefix + "weight" in state_dict
            and prefix + "u" not in state_dict
            and not self._plain_into_factors(state_dict, prefix, errors)
        ):
            return
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
        )

    def _plain_into_factors(self, state_dict: dict, prefix: str, errors: list[str]) -> bool:
        """Rewrite a plain layer's ``weight`` entry into this layer's current form."""
        weight = state_dict[prefix + "weight"]
        if tuple(weight.shape) != self.spec.weight_shape:
            errors.append(
                f"size mismatch for {prefix}weight: copying a param with shape "
                f"{tuple(weight.shape)}, the shape in module {self.module_name!r} is "
                f"{self.spec.weight_shape}"
            )
            return False
        state_dict[prefix + "rank"] = self.rank.detach().clone()
        if self.is_dense:
            return True
        ref = self.u
        with torch.no_grad(), torch.inference_mode(False):
            matrix = weight.detach().to(device=ref.device).reshape(self.matrix_shape)
            if not _all_finite(matrix):
                errors.append(f"{prefix}weight: NaN or infinite values")
                return False
            work = matrix.to(svd.working_dtype(ref.dtype))
            change = RankChange.from_dense(work, self.current_rank, ref.dtype, prefix + "weight")
        assert change.new is not None and change.frozen is not None
        parts = (*change.new, change.frozen)
        for name, value in zip(("u", "s", "vh", "w_frozen"), parts, strict=True):
            state_dict[prefix + name] = value
        del state_dict[prefix + "weight"]
        return True

    def _recompose(self, parts: dict[str, Tensor]) -> Tensor | None:
        u, s, vh, frozen = (parts[k] for k in self.own_weight_keys)
        m, n = self.matrix_shape
        r = u.shape[-1] if u.dim() == 2 else -1
        shapes = (tuple(u.shape), tuple(s.shape), tuple(vh.shape), tuple(frozen.shape))
        if shapes != ((m, r), (r,), (r, n), (m, n)):
            return None
        return self._compose(u, s, vh, frozen)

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

    def _output_padding(self, x: Tensor, output_size: list[int]) -> int:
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
        """The training path for input ``x``: ``self.path``, or the multiply-add rule."""
        if self.path != "auto":
            return self.path
        rank = self._parameters["u"].shape[1]  # type: ignore[union-attr]
        key = (x.shape, x.requires_grad, rank, True)
        choice = self._choices.get(key)
        if choice is None:
            choice = paths.choose(self.spec, rank, tuple(x.shape), x.requires_grad)
            self._choices[key] = choice
        return choice  # type: ignore[return-value]

    def _factorised(self, x: Tensor, rank: int) -> bool:
        key = (x.shape, False, rank, False)
        choice = self._choices.get(key)
        if choice is None:
            choice = paths.factorised_is_cheaper(self.spec, rank, tuple(x.shape))
            self._choices[key] = choice
        return bool(choice)

    def forward(self, x: Tensor, output_size: list[int] | None = None) -> Tensor:
        output_padding = None if output_size is None else self._output_padding(x, output_size)
        params = self._parameters
        bias = params["bias"]
        weight = params.get("weight")
        if weight is not None:
            if weight.requires_grad and torch.is_grad_enabled():
                return self.spec.dense(x, weight, bias, output_padding)
            return frozen_dense(self.spec, x, weight, bias, output_padding)
        u, s, vh = params["u"], params["s"], params["vh"]
        w = paths.FactoredWeight(self._buffers["w_frozen"], u, s, vh)  # type: ignore[arg-type]
        if torch.is_grad_enabled() and (u.requires_grad or s.requires_grad or vh.requires_grad):  # type: ignore[union-attr]
            return paths.train(self.choose_path(x), self.spec, x, w, bias, output_padding)
        factorised = self._factorised(x, u.shape[1])  # type: ignore[union-attr]
        return paths.frozen(self.spec, x, w, bias, output_padding, factorised)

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
