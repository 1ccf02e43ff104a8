"""The ways one rank-modulated layer can compute ``y = (W_frozen + U diag(s) Vh) x + b``.

All paths compute the same function and the same gradients for x, U, s, Vh and b (the tests
compare each against :func:`reference`); they differ in cost:

``reference``
    Recompose the weight, then one ordinary layer call. Autograd computes the dense weight
    gradient and projects it onto the factors. Simple; the yardstick for the others.
``split``
    Keep ``W_frozen`` dense and run the trainable part factorised (``Vh`` then ``U diag(s)``).
    The frozen part then costs a forward and an input gradient only, no weight gradient.
``split_gemm``
    The same split with the trainable part as matrix products on the unfolded input
    (Conv1d only), which a CPU runs faster than small convolutions on short sequences.
``merged``
    Recompose the weight for one dense forward and one dense input gradient, but compute the
    factor gradients from the factorised intermediates instead of from a dense weight gradient.
``dense``
    A layer at its full rank holds an ordinary weight: exactly the plain layer's computation.

On a CPU, PyTorch's oneDNN convolution computes the full weight gradient whenever the *bias*
gradient is requested, even if the weight needs none (measured here: a frozen-weight Conv1d
with a trainable bias costs 0.96-1.24x the fully trainable one; with the bias added outside
the convolution, 0.40-0.68x). So whenever a convolution weight needs no gradient, the bias is
added outside the convolution (:func:`bias_outside`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from drift_policy.modulation.spec import LayerSpec

PATHS = ("reference", "split", "split_gemm", "merged")


class Factors(NamedTuple):
    """A factored layer's weight: ``w_frozen + u diag(s) vh``."""

    w_frozen: Tensor
    u: Tensor
    s: Tensor
    vh: Tensor


def bias_outside(spec: LayerSpec, x: Tensor, bias: Tensor | None) -> bool:
    """Whether to add a trainable bias outside a frozen-weight convolution (see module doc)."""
    return (
        bias is not None
        and bias.requires_grad
        and torch.is_grad_enabled()
        and spec.kind != "linear"
        and x.device.type == "cpu"
    )


def add_bias(spec: LayerSpec, y: Tensor, bias: Tensor) -> Tensor:
    """``y + bias`` broadcast over the channel dimension of a layer's output."""
    if spec.kind == "linear":
        return y + bias
    return y + bias.unsqueeze(-1)


def frozen_dense(
    spec: LayerSpec, x: Tensor, weight: Tensor, bias: Tensor | None, output_padding: int | None
) -> Tensor:
    """A layer call with a weight that needs no gradient (the bias may need one)."""
    if bias_outside(spec, x, bias):
        assert bias is not None
        return add_bias(spec, spec.dense(x, weight, None, output_padding), bias)
    return spec.dense(x, weight, bias, output_padding)


def recompose(w_frozen: Tensor, u: Tensor, s: Tensor, vh: Tensor) -> Tensor:
    """``W_frozen + U diag(s) Vh`` as an (m, n) matrix, differentiable in the factors."""
    return torch.addmm(w_frozen, u * s, vh)


def reference(
    spec: LayerSpec,
    x: Tensor,
    f: Factors,
    bias: Tensor | None,
    output_padding: int | None = None,
) -> Tensor:
    """Recompose the weight, then one ordinary layer call."""
    weight = recompose(*f).view(spec.weight_shape)
    return spec.dense(x, weight, bias, output_padding)


def split(
    spec: LayerSpec,
    x: Tensor,
    f: Factors,
    bias: Tensor | None,
    output_padding: int | None = None,
) -> Tensor:
    """Dense frozen part (no weight gradient) plus the trainable part run factorised."""
    frozen = frozen_dense(spec, x, f.w_frozen.view(spec.weight_shape), bias, output_padding)
    return frozen + spec.factorised(x, f.u * f.s, f.vh, output_padding)


def _padding(spec: LayerSpec) -> tuple[int, int]:
    """(left, right) input padding of a Conv1d, as F.conv1d applies it."""
    if spec.padding_mode != "zeros":
        left, right = spec.reversed_padding
        return left, right
    if spec.padding == "valid":
        return 0, 0
    if spec.padding == "same":
        total = spec.dilation * (spec.kernel_size - 1)
        return total // 2, total - total // 2
    return int(spec.padding), int(spec.padding)


def _columns(spec: LayerSpec, xp: Tensor) -> Tensor:
    """im2col of a padded input: (B * L_out, C_in * k), columns in the weight's order."""
    k, d, stride = spec.kernel_size, spec.dilation, spec.stride
    windows = xp.unfold(2, d * (k - 1) + 1, stride)  # (B, C, L_out, span)
    if d > 1:
        windows = windows[..., ::d]
    return windows.permute(0, 2, 1, 3).reshape(-1, xp.shape[1] * k)


class _SplitGemm(torch.autograd.Function):
    """The split path for Conv1d with the trainable part as plain matrix products.

    oneDNN runs small convolutions on short sequences slowly (its weight gradient reached 14-24
    GMAC/s at length 4 on these CPUs, against 60-70 for a matrix product), so the trainable part
    is computed on the unfolded input: ``Z = X_col Vh^T``, ``Y_t = Z (U diag(s))^T``, and in
    backward ``dVh = dZ^T X_col``, ``dU diag(s) = dY^T Z``. The input gradients (frozen part
    from ``dy``, trainable part from ``dZ``) are oneDNN input-gradient calls, which skip the
    zero padding (folding ``dZ Vh`` back cost 4 ns per element here, more than the call). The
    frozen forward keeps the convolution's own zero padding: on pre-padded input oneDNN was
    20-45% slower at length 4, because it then multiplies the padding zeros too. ``X_col`` is
    rebuilt in backward rather than kept, so the saved activations grow only by ``Z``.
    """

    @staticmethod
    def forward(ctx, x, w_frozen, u, s, vh, spec, conv_pad, col_pad):  # type: ignore[override]
        weight = w_frozen.view(spec.weight_shape)
        y = torch.nn.functional.conv1d(x, weight, None, spec.stride, conv_pad, spec.dilation)
        batch, m, length = y.shape
        xp = torch.nn.functional.pad(x, (col_pad, col_pad)) if col_pad else x
        z = _columns(spec, xp) @ vh.t()
        y += (z @ (u * s).t()).view(batch, length, m).transpose(1, 2)
        ctx.spec, ctx.conv_pad, ctx.col_pad = spec, conv_pad, col_pad
        ctx.save_for_backward(x, w_frozen, u, s, vh, z)
        return y

    @staticmethod
    def backward(ctx, dy):  # type: ignore[override]
        x, w_frozen, u, s, vh, z = ctx.saved_tensors
        spec: LayerSpec = ctx.spec
        pad = ctx.col_pad
        batch, m, length = dy.shape
        dy_rows = dy.transpose(1, 2).reshape(batch * length, m)
        dus = dy_rows.t() @ z
        dz = dy_rows @ (u * s)
        xp = torch.nn.functional.pad(x, (pad, pad)) if pad else x
        dvh = dz.t() @ _columns(spec, xp)
        dx = None
        if ctx.needs_input_grad[0]:
            # Both input gradients by oneDNN, which handles the padding: the frozen part's
            # from dy, the trainable part's from dz (r channels); cheaper than folding dX_col.
            r = vh.shape[0]
            common = ([spec.stride], [ctx.conv_pad], [spec.dilation], False, [0], 1)
            weight = w_frozen.view(spec.weight_shape)
            dx = torch.ops.aten.convolution_backward(
                dy, x, weight, None, *common, [True, False, False]
            )[0]
            dz_seq = dz.view(batch, length, r).transpose(1, 2).contiguous()
            vh_kernel = vh.view(r, spec.in_features, spec.kernel_size)
            dx += torch.ops.aten.convolution_backward(
                dz_seq, x, vh_kernel, None, *common, [True, False, False]
            )[0]
        return dx, None, dus * s, (dus * u).sum(0), dvh, None, None, None


def split_gemm(
    spec: LayerSpec,
    x: Tensor,
    f: Factors,
    bias: Tensor | None,
    output_padding: int | None = None,
) -> Tensor:
    """:class:`_SplitGemm` for Conv1d layers (other kinds use :func:`split`)."""
    if spec.kind != "conv1d" or not spec.factorisable:
        return split(spec, x, f, bias, output_padding)
    if x.dim() == 2:  # an unbatched (C, L) input
        return split_gemm(spec, x.unsqueeze(0), f, bias).squeeze(0)
    left, right = _padding(spec)
    if spec.padding_mode == "zeros" and left == right:
        y = _SplitGemm.apply(x, *f, spec, left, left)
    else:  # padding modes and asymmetric "same": pad explicitly, autograd handles F.pad
        mode = "constant" if spec.padding_mode == "zeros" else spec.padding_mode
        xp = torch.nn.functional.pad(x, (left, right), mode=mode)
        y = _SplitGemm.apply(xp, *f, spec, 0, 0)
    return y if bias is None else add_bias(spec, y, bias)


def merged(
    spec: LayerSpec,
    x: Tensor,
    f: Factors,
    bias: Tensor | None,
    output_padding: int | None = None,
) -> Tensor:
    """One dense forward and input gradient with the recomposed weight (no dense weight
    gradient); the factor gradients come from the factorised trainable part evaluated on a
    detached input, whose value is subtracted again so that it adds exactly zero."""
    with torch.no_grad():
        weight = recompose(*f).view(spec.weight_shape)
    y = frozen_dense(spec, x, weight, bias, output_padding)
    trainable = spec.factorised(x.detach(), f.u * f.s, f.vh, output_padding)
    return y + (trainable - trainable.detach())


COMPUTE = {"reference": reference, "split": split, "split_gemm": split_gemm, "merged": merged}
