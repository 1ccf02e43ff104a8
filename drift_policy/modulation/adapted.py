"""The common base of rank-modulated and LoRA layers."""

from __future__ import annotations

from torch import Tensor, nn

from drift_policy.modulation.spec import LayerSpec


class AdaptedLayer(nn.Module):
    """A Conv1d / ConvTranspose1d / Linear replaced by this package: its settings (``spec``),
    its name in the model (for messages), and an int64 ``rank`` buffer that state dicts carry.

    Subclasses provide ``effective_weight()`` (the weight they compute with, shaped like the
    plain layer's), ``trainable_tensors()`` and ``to_plain()``.
    """

    spec: LayerSpec
    module_name: str
    rank: Tensor

    @property
    def matrix_shape(self) -> tuple[int, int]:
        """(m, n) of the weight seen as a matrix (see :mod:`drift_policy.modulation.spec`)."""
        return self.spec.matrix_shape

    @property
    def max_rank(self) -> int:
        """The layer's full rank, min(m, n)."""
        return self.spec.max_rank

    @property
    def current_rank(self) -> int:
        return int(self.rank)

    def effective_weight(self) -> Tensor:
        raise NotImplementedError

    def trainable_tensors(self) -> dict[str, nn.Parameter]:
        raise NotImplementedError

    def to_plain(self) -> nn.Module:
        raise NotImplementedError
