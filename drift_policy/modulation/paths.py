"""The ways one rank-modulated layer can compute ``y = (W_frozen + U diag(s) Vh) x + b``.

All paths compute the same function and the same gradients for x, U, s, Vh and b (the tests
compare each against :func:`reference`); they differ in cost:

``reference``
    Recompose the weight, then one ordinary layer call. Autograd computes the dense weight
    gradient and projects it onto the factors. Simple; the yardstick for the others.
``split``
    Keep ``W_frozen`` dense and run the trainable part factorised (``Vh`` then ``U diag(s)``).
    The frozen part then costs a forward and an input gradient only, no weight gradient.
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

import torch
from torch import Tensor

from drift_policy.modulation.spec import LayerSpec

PATHS = ("reference", "split", "merged")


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
    w_frozen: Tensor,
    u: Tensor,
    s: Tensor,
    vh: Tensor,
    bias: Tensor | None,
    output_padding: int | None = None,
) -> Tensor:
    """Recompose the weight, then one ordinary layer call."""
    weight = recompose(w_frozen, u, s, vh).view(spec.weight_shape)
    return spec.dense(x, weight, bias, output_padding)


def split(
    spec: LayerSpec,
    x: Tensor,
    w_frozen: Tensor,
    u: Tensor,
    s: Tensor,
    vh: Tensor,
    bias: Tensor | None,
    output_padding: int | None = None,
) -> Tensor:
    """Dense frozen part (no weight gradient) plus the trainable part run factorised."""
    frozen = frozen_dense(spec, x, w_frozen.view(spec.weight_shape), bias, output_padding)
    return frozen + spec.factorised(x, u * s, vh, output_padding)


def merged(
    spec: LayerSpec,
    x: Tensor,
    w_frozen: Tensor,
    u: Tensor,
    s: Tensor,
    vh: Tensor,
    bias: Tensor | None,
    output_padding: int | None = None,
) -> Tensor:
    """One dense forward and input gradient with the recomposed weight (no dense weight
    gradient); the factor gradients come from the factorised trainable part evaluated on a
    detached input, whose value is subtracted again so that it adds exactly zero."""
    with torch.no_grad():
        weight = recompose(w_frozen, u, s, vh).view(spec.weight_shape)
    y = frozen_dense(spec, x, weight, bias, output_padding)
    trainable = spec.factorised(x.detach(), u * s, vh, output_padding)
    return y + (trainable - trainable.detach())


COMPUTE = {"reference": reference, "split": split, "merged": merged}
