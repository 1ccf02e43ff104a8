"""How a factored layer computes ``y = (W_frozen + U diag(s) Vh) x + b``, and which way it uses.

All paths compute the same function and the same gradients for x, U, s, Vh and b (the tests
compare them); they differ in cost. ``m x n`` is the weight matrix, ``r`` the rank, ``p`` the
number of positions the matrix is applied to (batch times output length for a Conv1d).

Training (the factors need gradients):

``reference``
    Recompose ``W`` (``m n r`` multiply-adds), then one ordinary layer call; the backward pass
    asks the library for the dense weight gradient and projects it onto the factors
    (``2 m n r``). The same kernel calls as a plain layer plus three small products: the cheapest
    where everything is small. Plain autograd, no custom function: measured 100-180 us per
    layer faster than the same computation as one custom autograd node on (16-256)-channel
    Conv1d layers (the Python backward's overhead). Works for every layer kind (the only path
    for ConvTranspose1d, Linear and grouped convolutions).
``recompose`` (Conv1d)
    The same forward; backward computes only the input gradient with the library and the factor
    gradients from matrix products on the unfolded input (``2 r (m + n) p``) instead of a dense
    weight gradient (``m n p``, which oneDNN runs slowly on short sequences).
``factored`` (Conv1d)
    No recomposition: the frozen part runs as a convolution that needs no weight gradient, the
    trainable part as matrix products on the unfolded input (``3 r (m + n) p`` in all, plus a
    second input-gradient call): the cheapest for wide layers at low rank on short sequences.

:func:`choose` picks the path with the fewest multiply-adds (ties go to the path listed first),
a rule with no fitted constants; ``benchmarks/rank_step.py --check-paths`` times every path of
every distinct layer shape against it.

No factor gradient (``torch.no_grad``, inference, frozen factors): recompose and run one
ordinary call (``m n r``) or run the frozen part plus the factorised trainable part
(``r (m + n) p``), whichever needs fewer multiply-adds; the input gradient, if needed, comes
from autograd. Nothing is cached between calls: every call reads the current tensors, however
they were updated.

Under ``torch.autocast`` the custom functions compute in the autocast dtype, as the plain layer
would, and return the factor gradients in the factors' dtype; recomposition is done in the
factors' dtype first, then cast once.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from drift_policy.adapted.functional import add_bias, frozen_dense
from drift_policy.adapted.spec import LayerSpec

#: Training paths, in the order ties are broken.
PATHS = ("reference", "recompose", "factored")

_conv_backward = torch.ops.aten.convolution_backward


class FactoredWeight(NamedTuple):
    """A factored layer's weight: ``w_frozen + u diag(s) vh`` (w_frozen as an m x n matrix)."""

    w_frozen: Tensor
    u: Tensor
    s: Tensor
    vh: Tensor


def fast_conv(spec: LayerSpec) -> bool:
    """Whether the Conv1d-specific paths apply (a Conv1d without groups)."""
    return spec.kind == "conv1d" and spec.groups == 1


# -- choosing ---------------------------------------------------------------------------------


def training_costs(
    spec: LayerSpec, rank: int, shape: tuple[int, ...], needs_dx: bool
) -> dict[str, int]:
    """Multiply-adds of one forward and backward pass of each applicable training path."""
    m, n = spec.matrix_shape
    p, r, mn = spec.positions(shape), rank, m * n
    dx = mn * p if needs_dx else 0
    costs = {"reference": 2 * mn * p + dx + 3 * mn * r}
    if fast_conv(spec):
        costs["recompose"] = mn * p + dx + mn * r + 2 * r * (m + n) * p
        costs["factored"] = mn * p + dx + 3 * r * m * p + (3 if needs_dx else 2) * r * n * p
    return costs


def choose(spec: LayerSpec, rank: int, shape: tuple[int, ...], needs_dx: bool) -> str:
    """The training path with the fewest multiply-adds (see the module doc)."""
    costs = training_costs(spec, rank, shape, needs_dx)
    return min(costs, key=lambda name: (costs[name], PATHS.index(name)))


def factorised_is_cheaper(spec: LayerSpec, rank: int, shape: tuple[int, ...]) -> bool:
    """For a call without factor gradients: frozen part + factorised trainable part
    (``r (m + n) p``) against recomposition (``m n r``)."""
    m, n = spec.matrix_shape
    return spec.factorisable and (m + n) * spec.positions(shape) < m * n


# -- helpers ----------------------------------------------------------------------------------


class _Geometry(NamedTuple):
    """What the Conv1d functions need of a layer (plain numbers: traceable by torch.compile)."""

    kernel: int
    stride: int
    padding: int  # symmetric zero padding the convolution applies
    dilation: int


def _geometry(spec: LayerSpec) -> tuple[_Geometry, tuple[int, int] | None]:
    """The convolution's geometry, and an explicit (left, right) padding to apply first when the
    padding is not symmetric zeros (padding modes, asymmetric "same")."""
    left, right = spec.conv_padding()
    explicit = None
    if spec.padding_mode != "zeros":
        explicit = (0, 0)  # pad_input applies the mode's padding
    elif left != right:
        explicit, left = (left, right), 0
    return _Geometry(spec.kernel_size, spec.stride, left, spec.dilation), explicit


def _columns(x: Tensor, g: _Geometry) -> Tensor:
    """im2col: (B * L_out, k * C) rows of the (zero-padded) input, tap-major (``k`` then
    ``C``): the input is copied once, channels last, into a zero-padded buffer, whose
    overlapping windows are then contiguous runs of ``k * C`` numbers (a faster gather than
    unfolding the channels-first input, measured 1.4-2x here). Pair with :func:`_tap_major`."""
    batch, channels, length = x.shape
    padded = length + 2 * g.padding
    buffer = x.new_zeros(batch, padded, channels)
    buffer[:, g.padding : g.padding + length] = x.transpose(1, 2)
    out = (padded - g.dilation * (g.kernel - 1) - 1) // g.stride + 1
    windows = buffer.as_strided(
        (batch, out, g.kernel, channels),
        (padded * channels, g.stride * channels, g.dilation * channels, 1),
    )
    return windows.reshape(batch * out, g.kernel * channels)


def _tap_major(vh: Tensor, g: _Geometry) -> Tensor:
    """``vh`` (r, C * k) in the column order of :func:`_columns`: (r, k * C)."""
    r = vh.shape[0]
    return vh.view(r, -1, g.kernel).transpose(1, 2).reshape(r, -1)


def _channel_major(grad: Tensor, g: _Geometry) -> Tensor:
    """The inverse of :func:`_tap_major` for a gradient of shape (r, k * C)."""
    r = grad.shape[0]
    return grad.view(r, g.kernel, -1).transpose(1, 2).reshape(r, -1)


def _input_grad(dy: Tensor, x: Tensor, weight: Tensor, g: _Geometry) -> Tensor:
    """The input gradient of a convolution (no weight or bias gradient: see functional.py)."""
    return _conv_backward(
        dy, x, weight, None, [g.stride], [g.padding], [g.dilation], False, [0], 1,
        [True, False, False],
    )[0]  # fmt: skip


def _rows(dy: Tensor) -> Tensor:
    """(B, m, L) -> (B * L, m): one row per output position."""
    return dy.transpose(1, 2).reshape(-1, dy.shape[1])


def _factor_grads(gp: Tensor, u: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
    """Gradients of u and s from the gradient of ``P = u * s``."""
    return gp * s, (gp * u).sum(0)


def _compute_dtype(x: Tensor) -> torch.dtype | None:
    """The autocast dtype when autocast is on for x's device, else None."""
    device = x.device.type
    if torch.is_autocast_enabled(device):
        return torch.get_autocast_dtype(device)
    return None


# -- the Conv1d training functions ------------------------------------------------------------


class _RecomposeConv(torch.autograd.Function):
    """``recompose``: the reference forward; input gradient from the library, factor gradients
    from products on the unfolded input."""

    @staticmethod
    def forward(ctx, x, w_frozen, u, s, vh, bias, g, dtype):  # type: ignore[override]
        p = u * s
        weight = torch.addmm(w_frozen, p, vh).view(u.shape[0], x.shape[1], g.kernel)
        if dtype is not None:
            x, weight = x.to(dtype), weight.to(dtype)
            bias = None if bias is None else bias.to(dtype)
        y = F.conv1d(x, weight, bias, g.stride, g.padding, g.dilation)
        ctx.save_for_backward(x, weight, u, s, vh, p)
        ctx.g, ctx.has_bias = g, bias is not None
        return y

    @staticmethod
    def backward(ctx, dy):  # type: ignore[override]
        x, weight, u, s, vh, p = ctx.saved_tensors
        g = ctx.g
        dy = dy.to(weight.dtype)
        dx = _input_grad(dy, x, weight, g) if ctx.needs_input_grad[0] else None
        rows = _rows(dy)
        db = rows.sum(0, dtype=u.dtype) if ctx.has_bias else None
        cols = _columns(x, g)
        low = rows.dtype
        z = cols @ _tap_major(vh.to(low), g).t()
        gp = (rows.t() @ z).to(u.dtype)
        gvh = _channel_major((rows @ p.to(low)).t() @ cols, g).to(u.dtype)
        gu, gs = _factor_grads(gp, u, s)
        return dx, None, gu, gs, gvh, db, None, None


class _FactoredConv(torch.autograd.Function):
    """``factored``: frozen convolution (no weight gradient) plus the trainable part as products on
    the unfolded input, which is kept for the backward pass (k times the input's size: the
    time of a second unfolding was the larger cost)."""

    @staticmethod
    def forward(ctx, x, w_frozen, u, s, vh, bias, g, dtype):  # type: ignore[override]
        m = u.shape[0]
        p = u * s
        frozen = w_frozen.view(m, x.shape[1], g.kernel)
        if dtype is not None:
            x, frozen, vh_c, p_c = x.to(dtype), frozen.to(dtype), vh.to(dtype), p.to(dtype)
            bias = None if bias is None else bias.to(dtype)
        else:
            vh_c, p_c = vh, p
        y = F.conv1d(x, frozen, None, g.stride, g.padding, g.dilation)
        batch, _, length = y.shape
        cols = _columns(x, g)
        z = cols @ _tap_major(vh_c, g).t()
        t = z @ p_c.t() if bias is None else torch.addmm(bias, z, p_c.t())
        y += t.view(batch, length, m).transpose(1, 2)
        ctx.save_for_backward(x, frozen, u, s, vh, p, z, cols)
        ctx.g, ctx.has_bias = g, bias is not None
        return y

    @staticmethod
    def backward(ctx, dy):  # type: ignore[override]
        x, frozen, u, s, vh, p, z, cols = ctx.saved_tensors
        g = ctx.g
        low = z.dtype
        dy = dy.to(low)
        batch, _, length = dy.shape
        rows = _rows(dy)
        db = rows.sum(0, dtype=u.dtype) if ctx.has_bias else None
        gp = (rows.t() @ z).to(u.dtype)
        dz = rows @ p.to(low)
        gvh = _channel_major(dz.t() @ cols, g).to(u.dtype)
        dx = None
        if ctx.needs_input_grad[0]:
            r = vh.shape[0]
            dx = _input_grad(dy, x, frozen, g)
            dz_seq = dz.view(batch, length, r).transpose(1, 2).contiguous()
            dx += _input_grad(dz_seq, x, vh.to(low).view(r, x.shape[1], g.kernel), g)
        gu, gs = _factor_grads(gp, u, s)
        return dx, None, gu, gs, gvh, db, None, None


_CONV_FUNCTIONS = {"recompose": _RecomposeConv, "factored": _FactoredConv}


# -- calls ------------------------------------------------------------------------------------


def reference(
    spec: LayerSpec, x: Tensor, w: FactoredWeight, bias: Tensor | None, output_padding: int | None
) -> Tensor:
    """Recompose the weight, then one ordinary layer call, all through autograd (any layer
    kind). The recomposition runs with autocast off, in the factors' dtype; the layer call
    casts the weight once, as it would a plain layer's."""
    with torch.autocast(x.device.type, enabled=False):
        weight = torch.addmm(w.w_frozen, w.u * w.s, w.vh).view(spec.weight_shape)
    return spec.dense(x, weight, bias, output_padding)


def train(
    path: str,
    spec: LayerSpec,
    x: Tensor,
    w: FactoredWeight,
    bias: Tensor | None,
    output_padding: int | None,
) -> Tensor:
    """One training call on ``path`` (Conv1d-specific paths fall back to ``reference`` for
    other layers)."""
    if path == "reference" or not fast_conv(spec):
        return reference(spec, x, w, bias, output_padding)
    if x.dim() == 2:  # an unbatched (C, L) input
        return train(path, spec, x.unsqueeze(0), w, bias, output_padding).squeeze(0)
    g, explicit = _geometry(spec)
    if explicit is not None:
        x = spec.pad_input(x) if spec.padding_mode != "zeros" else F.pad(x, explicit)
    dtype = _compute_dtype(x)
    function = _CONV_FUNCTIONS[path]
    if dtype is None:
        return function.apply(x, *w, bias, g, None)
    with torch.autocast(x.device.type, enabled=False):
        return function.apply(x, *w, bias, g, dtype)


def frozen(
    spec: LayerSpec,
    x: Tensor,
    w: FactoredWeight,
    bias: Tensor | None,
    output_padding: int | None,
    factorised: bool,
) -> Tensor:
    """A call without factor gradients (x and the bias may still need one). Grouped layers
    always recompose (their trainable part does not factor into two layer calls)."""
    if not factorised or not spec.factorisable:
        with torch.no_grad():
            weight = torch.addmm(w.w_frozen, w.u * w.s, w.vh).view(spec.weight_shape)
        return frozen_dense(spec, x, weight, bias, output_padding)
    y = frozen_dense(spec, x, w.w_frozen.view(spec.weight_shape), bias, output_padding)
    u, s, vh = (t.detach() for t in (w.u, w.s, w.vh))
    if fast_conv(spec) and x.dim() == 3:
        g, explicit = _geometry(spec)
        xp = x
        if explicit is not None:
            xp = spec.pad_input(x) if spec.padding_mode != "zeros" else F.pad(x, explicit)
        low = y.dtype
        t = (_columns(xp.to(low), g) @ _tap_major(vh.to(low), g).t()) @ (u * s).to(low).t()
        return y + t.view(y.shape[0], y.shape[2], y.shape[1]).transpose(1, 2)
    return y + spec.factorised(x, u * s, vh, output_padding).to(y.dtype)


__all__ = [
    "PATHS",
    "FactoredWeight",
    "add_bias",
    "choose",
    "factorised_is_cheaper",
    "fast_conv",
    "frozen",
    "reference",
    "train",
    "training_costs",
]
