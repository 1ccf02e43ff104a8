"""The common base of rank-modulated and LoRA layers, and the record of what a change replaced."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch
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
    plain layer's), ``weight_terms()``, ``trainable_tensors()`` and ``to_plain()``, and name in
    ``own_weight_keys`` the state-dict entries that hold their weight in parts.

    **State dicts speak to plain loaders too.** A layer whose weight is held in parts saves,
    beside the parts, its effective weight under the plain layer's key ``weight``. A plain
    model (the network before :func:`~drift_policy.modulate`, a framework's
    ``from_pretrained``) loading such a state dict therefore gets the weights the adapted
    model computes with: loaded non-strictly it computes the same function (the parts are
    reported as unexpected keys), loaded strictly it fails on them; it never silently keeps
    its own initial weights. An adapted layer loading the state dict restores its parts exactly
    and checks that the saved ``weight`` still agrees with them, so a state dict whose
    ``weight`` was edited after saving is refused rather than half loaded.
    """

    #: The state-dict entries that hold the weight in parts, when the layer holds it so (a
    #: rank-modulated layer at full rank holds a plain ``weight`` instead).
    own_weight_keys: tuple[str, ...] = ()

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

    # -- state dicts ------------------------------------------------------------------------

    def _save_to_state_dict(self, destination, prefix, keep_vars):  # type: ignore[no-untyped-def]
        super()._save_to_state_dict(destination, prefix, keep_vars)
        if "weight" not in self._parameters:
            with torch.no_grad():
                destination[prefix + "weight"] = self.effective_weight().detach()

    def _take_saved_weight(self, state_dict: dict, prefix: str, errors: list[str]) -> None:
        """Remove the ``weight`` entry that :meth:`_save_to_state_dict` wrote beside the parts
        (the parts restore the layer), after checking that it is still their sum.

        Call first in ``_load_from_state_dict``, with the loader's own filtered copy of the
        state dict (the check reads only its entries). Does nothing when the state dict holds a
        plain layer's ``weight`` only, or only the parts.
        """
        key = prefix + "weight"
        parts = [prefix + k for k in self.own_weight_keys]
        if (
            key not in state_dict
            or not self.own_weight_keys
            or not all(k in state_dict for k in parts)
        ):
            return
        saved = state_dict.pop(key)
        with torch.no_grad():
            recomposed = self._recompose({k: state_dict[prefix + k] for k in self.own_weight_keys})
        if recomposed is None or tuple(saved.shape) != tuple(recomposed.shape):
            errors.append(
                f"{key}: shape {tuple(saved.shape)} does not match the parts "
                f"{', '.join(self.own_weight_keys)} of module {self.module_name!r}"
            )
            return
        saved = saved.detach().to(device=recomposed.device, dtype=recomposed.dtype)
        scale = float(recomposed.abs().max()) if recomposed.numel() else 0.0
        gap = float((saved - recomposed).abs().max()) if recomposed.numel() else 0.0
        # What recomposing on another device or thread count can change is rounding, far below
        # 1e-4 of the largest weight (or a few units in the last place of a 16-bit dtype).
        tolerance = max(1e-4, 4 * torch.finfo(recomposed.dtype).eps) * max(scale, 1e-30)
        if not gap <= tolerance:
            errors.append(
                f"{key} disagrees with the parts {', '.join(self.own_weight_keys)} of module "
                f"{self.module_name!r} (max difference {gap:.3g}, weights up to {scale:.3g}): "
                "the state dict was changed after saving. Delete its weight entry to load the "
                "parts"
            )

    def _recompose(self, parts: dict[str, Tensor]) -> Tensor | None:
        """The effective weight (the plain layer's shape) from the state-dict parts named in
        ``own_weight_keys``, or None if they do not fit together."""
        raise NotImplementedError
