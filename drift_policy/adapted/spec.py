"""What a layer computes, separated from its weight: the settings of a Conv1d, ConvTranspose1d
or Linear, the matrix view of its weight, and the functional operations built from them (shared
by rank modulation and LoRA).

The matrix view. A weight tensor is seen as the matrix ``weight.reshape(weight.shape[0], -1)``:

==================  ======================  ==========================  ==================
layer               weight storage          matrix W (m x n)            factorised as
==================  ======================  ==========================  ==================
Conv1d              (C_out, C_in/g, k)      m = C_out, n = C_in/g * k   k-tap conv, then 1x1
ConvTranspose1d     (C_in, C_out/g, k)      m = C_in,  n = C_out/g * k  1x1, then k-tap convT
Linear              (out, in)               m = out,   n = in           two linear maps
==================  ======================  ==========================  ==================

Why this view and not the paper's (m = C_out * k, n = C_in):

- It is a free view of the contiguous weight: recomposing ``W_frozen + U diag(S) V^T`` writes
  straight into the convolution's layout, with no permutation or copy.
- ``V^T`` reshaped to (r, C_in, k) is itself a convolution with the layer's stride, padding and
  dilation, and ``U diag(S)`` a 1x1 convolution, so the trainable part runs as two ordinary
  convolutions (for ConvTranspose1d the order is reversed).
- The largest full rank of the paper-size ConditionalUnet1D, down_dims (512, 1024, 2048), is
  then 2048, the paper's r_max; with (C_out * k, C_in) the first up-block convolution
  (C_in = 4096, C_out = 1024, k = 5) would reach rank 4096.
- It is the convention of PEFT's LoRA for convolutions; the first layer of a U-Net (few input
  channels) gets a higher maximum rank, min(C_out, C_in * k), than with the paper's view.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from drift_policy.exceptions import UnsupportedLayerError

LayerKind = Literal["conv1d", "conv_transpose1d", "linear"]

#: The layer types the adapter can reproduce; ``modulate(layers=...)`` picks among them.
SUPPORTED_TYPES: tuple[type[nn.Module], ...] = (nn.Conv1d, nn.ConvTranspose1d, nn.Linear)


@dataclasses.dataclass(frozen=True)
class LayerSpec:
    """The settings of one Conv1d, ConvTranspose1d or Linear layer (everything but its tensors)."""

    kind: LayerKind
    in_features: int
    out_features: int
    kernel_size: int = 1
    stride: int = 1
    padding: int | str = 0
    dilation: int = 1
    groups: int = 1
    padding_mode: str = "zeros"
    output_padding: int = 0
    # nn.Conv1d's explicit padding for non-"zeros" padding modes (left, right).
    reversed_padding: tuple[int, ...] = (0, 0)

    @classmethod
    def from_layer(cls, layer: nn.Module, name: str) -> LayerSpec:
        """Read the settings of ``layer`` (named ``name`` in its model); reject what cannot be
        reproduced exactly."""
        _check_supported(layer, name)
        if isinstance(layer, nn.Linear):
            return cls("linear", layer.in_features, layer.out_features)
        assert isinstance(layer, (nn.Conv1d, nn.ConvTranspose1d))
        kind: LayerKind = "conv_transpose1d" if isinstance(layer, nn.ConvTranspose1d) else "conv1d"
        padding = layer.padding if isinstance(layer.padding, str) else int(layer.padding[0])
        output_padding = (
            int(layer.output_padding[0]) if isinstance(layer, nn.ConvTranspose1d) else 0
        )
        return cls(
            kind,
            layer.in_channels,
            layer.out_channels,
            kernel_size=int(layer.kernel_size[0]),
            stride=int(layer.stride[0]),
            padding=padding,
            dilation=int(layer.dilation[0]),
            groups=int(layer.groups),
            padding_mode=str(layer.padding_mode),
            output_padding=output_padding,
            reversed_padding=tuple(int(p) for p in layer._reversed_padding_repeated_twice),
        )

    # -- the matrix view ----------------------------------------------------------------------

    @property
    def weight_shape(self) -> tuple[int, ...]:
        """Shape of the layer's weight tensor, as PyTorch stores it."""
        g = self.groups
        if self.kind == "linear":
            return (self.out_features, self.in_features)
        if self.kind == "conv1d":
            return (self.out_features, self.in_features // g, self.kernel_size)
        return (self.in_features, self.out_features // g, self.kernel_size)

    @property
    def matrix_shape(self) -> tuple[int, int]:
        """(m, n) of the weight seen as a matrix: the first storage dimension by the rest."""
        shape = self.weight_shape
        n = 1
        for d in shape[1:]:
            n *= d
        return shape[0], n

    @property
    def max_rank(self) -> int:
        """The layer's full rank, min(m, n)."""
        return min(self.matrix_shape)

    @property
    def factorisable(self) -> bool:
        """Whether the trainable part can run as two smaller layers (grouped layers cannot)."""
        return self.groups == 1

    # -- functional operations ----------------------------------------------------------------

    def _pad_input(self, x: Tensor) -> tuple[Tensor, int | str]:
        if self.padding_mode != "zeros":
            return self.pad_input(x), 0
        return x, self.padding

    def dense(
        self,
        x: Tensor,
        weight: Tensor,
        bias: Tensor | None,
        output_padding: int | None = None,
    ) -> Tensor:
        """The layer's own computation with a given weight (conv-shaped) and bias."""
        if self.kind == "linear":
            return F.linear(x, weight, bias)
        if self.kind == "conv1d":
            xp, padding = self._pad_input(x)
            return F.conv1d(xp, weight, bias, self.stride, padding, self.dilation, self.groups)
        return F.conv_transpose1d(
            x,
            weight,
            bias,
            self.stride,
            self.padding,
            self.output_padding if output_padding is None else output_padding,
            self.groups,
            self.dilation,
        )

    def factorised(
        self, x: Tensor, us: Tensor, vh: Tensor, output_padding: int | None = None
    ) -> Tensor:
        """``W x`` for ``W = us @ vh`` (us: m x r, vh: r x n) as two smaller operations."""
        r = vh.shape[0]
        if self.kind == "linear":
            return F.linear(F.linear(x, vh), us)
        if self.kind == "conv1d":
            xp, padding = self._pad_input(x)
            z = F.conv1d(
                xp, vh.view(r, self.in_features, self.kernel_size), None, self.stride, padding,
                self.dilation,
            )  # fmt: skip
            return F.conv1d(z, us.unsqueeze(-1))
        z = F.conv1d(x, us.t().unsqueeze(-1))
        return F.conv_transpose1d(
            z,
            vh.view(r, self.out_features, self.kernel_size),
            None,
            self.stride,
            self.padding,
            self.output_padding if output_padding is None else output_padding,
            1,
            self.dilation,
        )

    def conv_padding(self) -> tuple[int, int]:
        """(left, right) zero padding a Conv1d applies to its input (after any padding mode's
        own padding, which :meth:`pad_input` adds explicitly)."""
        if self.padding_mode != "zeros":
            return 0, 0
        if self.padding == "valid":
            return 0, 0
        if self.padding == "same":
            total = self.dilation * (self.kernel_size - 1)
            return total // 2, total - total // 2
        return int(self.padding), int(self.padding)

    def pad_input(self, x: Tensor) -> Tensor:
        """A Conv1d's input with its padding mode's padding applied ("zeros" pads nothing
        here: the convolution pads)."""
        if self.padding_mode == "zeros":
            return x
        return F.pad(x, self.reversed_padding, mode=self.padding_mode)

    def positions(self, shape: tuple[int, ...]) -> int:
        """How many times the weight matrix is applied to an input of ``shape``: batch times
        output length for a Conv1d, batch times input length for a ConvTranspose1d (each
        input position scatters one column), rows for a Linear."""
        if self.kind == "linear":
            rows = 1
            for d in shape[:-1]:
                rows *= d
            return rows
        batch = shape[0] if len(shape) == 3 else 1
        length = shape[-1]
        if self.kind == "conv_transpose1d":
            return batch * length
        if self.padding_mode != "zeros":
            length += sum(self.reversed_padding)
        left, right = self.conv_padding()
        span = self.dilation * (self.kernel_size - 1) + 1
        return batch * max((length + left + right - span) // self.stride + 1, 0)

    def build(self, weight: nn.Parameter, bias: nn.Parameter | None, training: bool) -> nn.Module:
        """An ordinary nn layer with these settings holding the given Parameter objects."""
        kwargs = {"bias": bias is not None, "device": "meta", "dtype": weight.dtype}
        if self.kind == "linear":
            layer: nn.Module = nn.Linear(self.in_features, self.out_features, **kwargs)
        elif self.kind == "conv1d":
            layer = nn.Conv1d(
                self.in_features, self.out_features, self.kernel_size, self.stride, self.padding,
                self.dilation, self.groups, padding_mode=self.padding_mode, **kwargs,
            )  # fmt: skip
        else:
            layer = nn.ConvTranspose1d(
                self.in_features, self.out_features, self.kernel_size, self.stride,
                self.padding, self.output_padding, self.groups, dilation=self.dilation,
                **kwargs,
            )  # fmt: skip
        layer.weight = weight
        layer.bias = bias
        layer.train(training)
        return layer

    def describe(self) -> str:
        """A short text like nn.Conv1d's repr arguments."""
        if self.kind == "linear":
            return f"linear, in_features={self.in_features}, out_features={self.out_features}"
        text = (
            f"{self.kind}, {self.in_features}, {self.out_features}, kernel_size={self.kernel_size}"
            f", stride={self.stride}, padding={self.padding!r}"
        )
        if self.dilation != 1:
            text += f", dilation={self.dilation}"
        if self.groups != 1:
            text += f", groups={self.groups}"
        if self.padding_mode != "zeros":
            text += f", padding_mode={self.padding_mode!r}"
        if self.output_padding:
            text += f", output_padding={self.output_padding}"
        return text


def _check_supported(layer: nn.Module, name: str) -> None:
    """Raise UnsupportedLayerError for layers whose behaviour the adapter would not reproduce."""
    where = f"module {name!r} ({type(layer).__name__})"
    base = next((t for t in SUPPORTED_TYPES if isinstance(layer, t)), None)
    if base is None:
        raise UnsupportedLayerError(
            f"{where}: only {', '.join(t.__name__ for t in SUPPORTED_TYPES)} can be adapted"
        )
    if type(layer).forward is not base.forward:
        raise UnsupportedLayerError(
            f"{where}: a subclass of {base.__name__} with its own forward() cannot be replaced "
            "without losing that behaviour; exclude it"
        )
    weight = getattr(layer, "weight", None)
    if isinstance(weight, nn.parameter.UninitializedParameter):
        raise UnsupportedLayerError(f"{where}: lazy layer not initialised yet; run one forward")
    if torch.nn.utils.parametrize.is_parametrized(layer):
        raise UnsupportedLayerError(f"{where}: parametrized weights are not supported")
    if layer._forward_pre_hooks or layer._forward_hooks:
        raise UnsupportedLayerError(
            f"{where}: forward hooks (e.g. weight_norm, spectral_norm) would be lost; remove them "
            "or exclude the layer"
        )
    if not isinstance(weight, nn.Parameter):
        raise UnsupportedLayerError(f"{where}: weight is {type(weight).__name__}, not a Parameter")
    if not weight.is_floating_point():
        raise UnsupportedLayerError(f"{where}: weight dtype {weight.dtype} is not floating point")
    if isinstance(layer, nn.Conv1d) and layer.padding_mode not in (
        "zeros",
        "reflect",
        "replicate",
        "circular",
    ):
        raise UnsupportedLayerError(f"{where}: padding_mode {layer.padding_mode!r} is unknown")
