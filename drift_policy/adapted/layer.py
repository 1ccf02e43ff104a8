"""The common base of rank-modulated and LoRA layers, and the record of what a change replaced."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from torch import Tensor, nn

from drift_policy.adapted.spec import LayerSpec
from drift_policy.exceptions import InvalidRankError

if TYPE_CHECKING:  # a leaf of the package: no import of either adapter at run time
    from drift_policy.modulation.rank_change import RankChange


def check_rank(rank: object, where: str) -> int:
    """``rank`` as an int >= 1, or InvalidRankError naming ``where`` and the value."""
    if isinstance(rank, bool) or not hasattr(rank, "__index__"):
        raise InvalidRankError(f"{where}: rank must be an integer, got {rank!r}")
    value = int(rank.__index__())  # type: ignore[attr-defined]
    if value < 1:
        raise InvalidRankError(f"{where}: rank must be >= 1, got {value}")
    return value


@dataclasses.dataclass(repr=False)
class Replacement:
    """Which trainable tensors of one layer a change replaced, and by what.

    A rank change (``u``, ``s``, ``vh`` or ``weight`` before and after), a re-orthonormalisation,
    a LoRA injection (``{"weight"}`` replaced by ``{"up", "down"}``), re-injection or merge
    (``{"up", "down"}`` replaced by ``{"weight"}``). ``layer`` is the module that holds the new
    tensors (after an injection the LoRA layer, after a merge the plain layer). ``old`` and
    ``new`` map parameter names to the tensors; the old tensors keep their values, so
    :func:`drift_policy.rebind_optimizer` can carry optimizer state over. ``rank_change`` is the
    :class:`~drift_policy.modulation.rank_change.RankChange` of a rank-modulated layer, whose
    maps carry the moments (``moments="project"``); LoRA changes have none (their adapters
    start fresh).
    """

    layer: nn.Module
    name: str
    old_rank: int
    new_rank: int
    old: dict[str, nn.Parameter]
    new: dict[str, nn.Parameter]
    rank_change: RankChange | None = None

    def __repr__(self) -> str:
        """One line with the layer's name, the ranks and the tensors' names and shapes: the
        dataclass default printed the layer and every tensor (a ``set_rank`` echoed in a REPL
        ran to hundreds of kilobytes)."""

        def tensors(group: dict[str, nn.Parameter]) -> str:
            return ", ".join(f"{k} {tuple(v.shape)}" for k, v in group.items())

        return (
            f"Replacement({self.name!r}, rank {self.old_rank} -> {self.new_rank}: "
            f"{tensors(self.old)} -> {tensors(self.new)})"
        )


class AdaptedLayer(nn.Module):
    """A Conv1d / ConvTranspose1d / Linear replaced by this package: its settings (``spec``),
    its name in the model (for messages), and an int64 ``rank`` buffer that state dicts carry.

    Subclasses provide ``effective_weight()`` (the weight they compute with, shaped like the
    plain layer's), ``weight_terms()``, ``trainable_tensors()`` and ``to_plain()``.
    """

    spec: LayerSpec
    module_name: str
    rank: Tensor

    @property
    def matrix_shape(self) -> tuple[int, int]:
        """(m, n) of the weight seen as a matrix (see :mod:`drift_policy.adapted.spec`)."""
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

    def weight_terms(self) -> tuple[Tensor, Tensor, Tensor, float] | None:
        """``(base, left, right, scale)`` with the effective weight matrix equal to
        ``base + scale * left @ right`` (base m x n, left m x r, right r x n), or None when the
        layer holds one dense weight. Lets callers (the EMA) work at the cost of the factors
        without recomposing."""
        raise NotImplementedError

    def trainable_tensors(self) -> dict[str, nn.Parameter]:
        raise NotImplementedError

    def to_plain(self) -> nn.Module:
        raise NotImplementedError
