"""Layer calls with a weight that needs no gradient (the frozen part of either adapter).

On a CPU, PyTorch's oneDNN convolution computes the full weight gradient whenever the *bias*
gradient is requested, even if the weight needs none (measured on these machines: a
frozen-weight Conv1d with a trainable bias cost 0.96-1.24x the fully trainable one; with the
bias added outside the convolution, 0.40-0.68x). So whenever a convolution weight needs no
gradient but its bias does, the bias is added outside the convolution.
"""

from __future__ import annotations

import torch
from torch import Tensor

from drift_policy.adapted.spec import LayerSpec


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
    """``y + bias`` broadcast over the channel dimension of a layer's output, in ``y``'s dtype
    (under autocast ``y`` is in the lower precision, as the plain layer's output would be)."""
    bias = bias.to(y.dtype)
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
