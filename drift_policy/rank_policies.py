"""Rank policies: how one rank value becomes a rank for every adapted layer.

The paper lowers every layer to the same rank r, capped at the layer's own full rank
min(m, n) (:class:`UniformRanks`, the default). In a U-Net most layers are narrower than the
widest one, so at r = r_max / 2 most of them are still at full rank and only the widest train
through factors, which is where factored training costs more than dense. The paper's
Limitations section names this and leaves adaptive per-block ranks to future work; two such
policies are here:

================== ==========================================================================
policy             the rank of a layer with full rank k, at scheduled rank r of r_max
================== ==========================================================================
``uniform``        min(r, k): the paper's rule
``relative``       ceil(k r / r_max): every layer at the same fraction of its own full rank
``energy``         the smallest rank whose top singular values hold a share of the layer's
                   spectral energy sum(sigma_i^2); the share falls from 1 at r_max to
                   ``final_share`` at the schedule's r_min, along the schedule's curve
================== ==========================================================================

A policy turns a scheduled rank into ``{layer name: rank}``; :func:`drift_policy.set_rank` and
:func:`drift_policy.set_lora_rank` take such a mapping as well as one int, and
:class:`~drift_policy.RankScheduler` takes ``policy=``. The helpers :func:`relative_ranks` and
:func:`energy_ranks` compute the mappings directly::

    dp.set_rank(model, dp.energy_ranks(model, 0.9), optimizer=opt)

The energy policy reads the layers' current effective weights, so the ranks it gives depend on
training so far; every data-parallel replica holds the same weights and so computes the same
ranks.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from drift_policy.adapted.layer import AdaptedLayer, check_rank
from drift_policy.adapted.select import layers_of, require_layers
from drift_policy.exceptions import InvalidRankError, ScheduleError

#: The names :func:`get_rank_policy` knows.
POLICY_NAMES: tuple[str, ...] = ("uniform", "relative", "energy")

__all__ = [
    "POLICY_NAMES",
    "EnergyRanks",
    "RankPolicy",
    "RelativeRanks",
    "UniformRanks",
    "adapted_layers",
    "energy_rank",
    "energy_ranks",
    "get_rank_policy",
    "relative_ranks",
]

#: ``(name, layer)`` pairs; a layer is anything with a ``max_rank`` (an adapted layer, a
#: :class:`~drift_policy.adapted.spec.LayerSpec`).
Layers = Sequence[tuple[str, Any]]


def adapted_layers(model: nn.Module) -> list[tuple[str, AdaptedLayer]]:
    """``(name, layer)`` for every rank-modulated or LoRA layer of ``model``, in module order."""
    return layers_of(model, AdaptedLayer)


def _require(model: nn.Module, caller: str) -> list[tuple[str, AdaptedLayer]]:
    return require_layers(model, AdaptedLayer, caller, "rank-modulated or LoRA layer")


def energy_rank(matrix: Tensor, share: float) -> int:
    """The smallest rank k whose top-k singular values of ``matrix`` hold at least ``share`` of
    its spectral energy ``sum(sigma_i^2)`` (its squared Frobenius norm); a zero matrix gives 1.

    The singular values come from the eigenvalues of the smaller Gram matrix in float64
    (values only: about m n min(m, n) multiply-adds)."""
    work = matrix.detach().to(torch.float64)
    side = work if work.shape[0] <= work.shape[1] else work.t()
    evals = torch.linalg.eigvalsh(side @ side.t()).flip(0).clamp_min(0.0)
    total = float(evals.sum())
    if total == 0.0:
        return 1
    cumulative = torch.cumsum(evals, 0) / total
    # A small allowance for rounding, so that share 1.0 means full rank, not "one more".
    reached = torch.nonzero(cumulative >= share - 1e-12)
    return int(reached[0]) + 1 if reached.numel() else int(evals.numel())


def _check_share(share: object, where: str) -> float:
    if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 < share <= 1:
        raise InvalidRankError(f"{where}: share must be a number in (0, 1], got {share!r}")
    return float(share)


def _check_fraction(fraction: object, where: str) -> float:
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float)):
        raise InvalidRankError(f"{where}: fraction must be a number in (0, 1], got {fraction!r}")
    if not 0 < fraction <= 1:
        raise InvalidRankError(f"{where}: fraction must be a number in (0, 1], got {fraction!r}")
    return float(fraction)


def relative_ranks(model: nn.Module, fraction: float) -> dict[str, int]:
    """``{name: ceil(fraction * full rank)}`` for every adapted layer: each layer at the same
    fraction of its own full rank (at least 1)."""
    value = _check_fraction(fraction, "relative_ranks")
    layers = _require(model, "relative_ranks")
    # The small allowance keeps an exact fraction (1/8 of 128) from rounding up by float error.
    return {n: max(1, math.ceil(value * m.max_rank - 1e-9)) for n, m in layers}


def energy_ranks(model: nn.Module, share: float) -> dict[str, int]:
    """``{name: energy_rank(effective weight, share)}`` for every adapted layer."""
    value = _check_share(share, "energy_ranks")
    layers = _require(model, "energy_ranks")
    with torch.no_grad():  # the composed weights need no autograd graph
        return {
            n: energy_rank(m.effective_weight().reshape(m.matrix_shape), value) for n, m in layers
        }


class RankPolicy(abc.ABC):
    """Turns the scheduled rank ``rank`` (between the schedule's ``r_min`` and ``r_max``, in
    units of the widest layer) into each layer's rank."""

    name: ClassVar[str]

    @abc.abstractmethod
    def layer_ranks(self, model: nn.Module, rank: int, r_max: int, r_min: int) -> dict[str, int]:
        """``{layer name: rank}`` for every adapted layer of ``model``."""

    def state(self) -> dict[str, object]:
        """What a checkpoint records of the policy (its name and arguments)."""
        return {"name": self.name, **dataclasses.asdict(self)}  # type: ignore[call-overload]


@dataclasses.dataclass(frozen=True)
class UniformRanks(RankPolicy):
    """Every layer at ``min(rank, its full rank)`` (the paper's rule)."""

    name: ClassVar[str] = "uniform"

    def layer_ranks(self, model: nn.Module, rank: int, r_max: int, r_min: int) -> dict[str, int]:
        return {n: min(rank, m.max_rank) for n, m in _require(model, "UniformRanks")}


@dataclasses.dataclass(frozen=True)
class RelativeRanks(RankPolicy):
    """Every layer at the fraction ``rank / r_max`` of its own full rank (rounded up)."""

    name: ClassVar[str] = "relative"

    def layer_ranks(self, model: nn.Module, rank: int, r_max: int, r_min: int) -> dict[str, int]:
        return relative_ranks(model, min(1.0, rank / r_max))


@dataclasses.dataclass(frozen=True)
class EnergyRanks(RankPolicy):
    """Every layer at the smallest rank that keeps a share of its spectral energy: 1 at
    ``r_max`` (full rank), ``final_share`` at ``r_min``, and in between linear in the
    scheduled rank, so the share follows the schedule's curve."""

    name: ClassVar[str] = "energy"
    final_share: float = 0.9

    def __post_init__(self) -> None:
        share = self.final_share
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 < share < 1:
            raise ScheduleError(f"EnergyRanks: final_share must be in (0, 1), got {share!r}")

    def share_at(self, rank: int, r_max: int, r_min: int) -> float:
        """The energy share kept at scheduled rank ``rank``."""
        if rank >= r_max:
            return 1.0
        span = r_max - r_min
        progress = 1.0 if span <= 0 else min(1.0, max(0.0, (r_max - rank) / span))
        return 1.0 - progress * (1.0 - self.final_share)

    def layer_ranks(self, model: nn.Module, rank: int, r_max: int, r_min: int) -> dict[str, int]:
        share = self.share_at(rank, r_max, r_min)
        if share >= 1.0:
            return {n: m.max_rank for n, m in _require(model, "EnergyRanks")}
        return energy_ranks(model, share)


def get_rank_policy(policy: str | RankPolicy, final_share: float | None = None) -> RankPolicy:
    """A policy from its name (``"uniform"``, ``"relative"``, ``"energy"``) or itself;
    ``final_share`` is the energy policy's (default 0.9) and only applies to it."""
    if isinstance(policy, RankPolicy):
        if final_share is not None:
            raise ScheduleError("get_rank_policy: final_share applies to a policy given by name")
        return policy
    if policy == "uniform" or policy == "relative":
        if final_share is not None:
            raise ScheduleError(
                f"get_rank_policy: final_share applies to the energy policy, not {policy!r}"
            )
        return UniformRanks() if policy == "uniform" else RelativeRanks()
    if policy == "energy":
        return EnergyRanks() if final_share is None else EnergyRanks(final_share)
    raise ScheduleError(f"get_rank_policy: policy must be one of {POLICY_NAMES}, got {policy!r}")


def resolve_ranks(layers: Layers, rank: int | Mapping[str, int], caller: str) -> dict[str, int]:
    """``rank`` (one int for every layer, capped at each layer's full rank, or a mapping from
    layer names to ranks) as ``{name: rank}`` for the layers it names; an unknown name, or a
    rank above its layer's full rank, is an InvalidRankError naming it."""
    if not isinstance(rank, Mapping):
        value = check_rank(rank, caller)
        top = max(layer.max_rank for _, layer in layers)
        if value > top:
            raise InvalidRankError(f"{caller}: rank {value} is above the largest layer rank {top}")
        return {n: min(value, layer.max_rank) for n, layer in layers}
    by_name = dict(layers)
    unknown = sorted(set(rank) - set(by_name))
    if unknown:
        raise InvalidRankError(
            f"{caller}: no adapted layer is named {unknown[0]!r} (the layers: "
            f"{', '.join(repr(n) for n in list(by_name)[:4])}{', ...' if len(by_name) > 4 else ''})"
        )
    out = {}
    for name, value in rank.items():
        checked = check_rank(value, f"{caller}: layer {name!r}")
        if checked > by_name[name].max_rank:
            raise InvalidRankError(
                f"{caller}: rank {checked} for layer {name!r} is above its full rank "
                f"{by_name[name].max_rank}"
            )
        out[name] = checked
    return out
