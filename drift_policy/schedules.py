"""Rank schedules: the paper's four decay functions and a scheduler that applies them.

For epoch ``i`` of ``T``, between ``r_max`` and ``r_min`` (floored, then clipped):

- linear:      r_max - (r_max - r_min) * i / T
- cosine:      r_min + 0.5 (r_max - r_min) (1 + cos(pi i / T))
- sigmoid:     r_max - (r_max - r_min) / (1 + exp(-tau (i - t_m))),  t_m = T / 2 by default
- exponential: r_min + (r_max - r_min) exp(-tau i)

``T`` is the number of offline (bootstrapping) epochs, as in the paper; pass offline plus
online epochs to spread the decay over both phases. After ``T`` the rank stays at ``r_min``.

Note on the sigmoid: far before the midpoint the formula is ``r_max - epsilon``, whose floor is
``r_max - 1``, so the first epochs run one rank below full. A layer below its full rank trains
through its factors, which costs more than a plain layer when the rank is that high;
``full_rank_margin=1`` raises such ranks to ``r_max`` (a documented deviation from the
formula, off by default).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from torch import nn

from drift_policy.exceptions import ScheduleError
from drift_policy.lora import lora_layers, set_lora_rank
from drift_policy.modulation.modulate import max_rank, set_rank
from drift_policy.optim import NOT_GIVEN, OptimizerArg
from drift_policy.rank_policies import RankPolicy, UniformRanks, get_rank_policy

DecayName = Literal["linear", "cosine", "sigmoid", "exponential"]
DECAYS: tuple[str, ...] = ("linear", "cosine", "sigmoid", "exponential")


def _raw_rank(
    decay: str, i: float, total: int, r_max: int, r_min: int, tau: float, mid: float
) -> float:
    span = r_max - r_min
    if decay == "linear":
        return r_max - span * (i / total)
    if decay == "cosine":
        return r_min + 0.5 * span * (1.0 + math.cos(math.pi * i / total))
    if decay == "sigmoid":
        z = -tau * (i - mid)
        # 1 / (1 + e^z), written to avoid overflow for large |z|.
        frac = math.exp(-z) / (1.0 + math.exp(-z)) if z > 0 else 1.0 / (1.0 + math.exp(z))
        return r_max - span * frac
    return r_min + span * math.exp(-tau * i)


@dataclasses.dataclass(frozen=True)
class RankSchedule:
    """One decay function with its arguments, checked at construction."""

    decay: DecayName
    r_max: int
    r_min: int
    total_epochs: int
    tau: float | None = None
    midpoint: float | None = None
    full_rank_margin: int = 0

    def __post_init__(self) -> None:
        if self.decay not in DECAYS:
            raise ScheduleError(f"RankSchedule: decay must be one of {DECAYS}, got {self.decay!r}")
        for name in ("r_max", "r_min", "total_epochs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ScheduleError(f"RankSchedule: {name} must be an int >= 1, got {value!r}")
        if self.r_min > self.r_max:
            raise ScheduleError(f"RankSchedule: r_min={self.r_min} is above r_max={self.r_max}")
        if self.decay in ("sigmoid", "exponential"):
            tau = self.tau
            if (
                tau is None
                or not isinstance(tau, (int, float))
                or not (tau > 0 and math.isfinite(tau))
            ):
                raise ScheduleError(
                    f"RankSchedule: {self.decay} decay needs a finite tau > 0, got {tau!r}"
                )
        elif self.tau is not None:
            raise ScheduleError(f"RankSchedule: {self.decay} decay takes no tau (got {self.tau!r})")
        if self.midpoint is not None and (
            self.decay != "sigmoid" or not math.isfinite(self.midpoint)
        ):
            raise ScheduleError(
                f"RankSchedule: midpoint applies to the sigmoid decay only (got {self.midpoint!r}"
                f" for {self.decay})"
            )
        if not isinstance(self.full_rank_margin, int) or self.full_rank_margin < 0:
            raise ScheduleError(
                f"RankSchedule: full_rank_margin must be an int >= 0, got {self.full_rank_margin!r}"
            )

    def rank_at(self, epoch: int) -> int:
        """The rank after ``epoch`` completed epochs (epoch 0: before training)."""
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
            raise ScheduleError(f"RankSchedule.rank_at: epoch must be an int >= 0, got {epoch!r}")
        mid = self.total_epochs / 2 if self.midpoint is None else self.midpoint
        raw = _raw_rank(
            self.decay, epoch, self.total_epochs, self.r_max, self.r_min, self.tau or 0.0, mid
        )
        rank = min(max(math.floor(raw), self.r_min), self.r_max)
        if epoch >= self.total_epochs:
            rank = self.r_min
        if rank >= self.r_max - self.full_rank_margin:
            rank = self.r_max
        return rank


class RankScheduler:
    """Sets a model's trainable rank once per epoch, keeping its optimizer consistent.

    Construction only checks its arguments: it does not touch the model. ``start()`` applies
    the first rank, ``schedule.rank_at(0)``, before the first epoch of a fresh run; ``step()``
    at the end of every epoch advances the epoch count and sets ``schedule.rank_at(epoch)``
    (by rank modulation, or with ``method="lora"`` by merging and re-injecting LoRA adapters),
    rebinding ``optimizer``::

        scheduler = RankScheduler(model, schedule, optimizer=opt)
        scheduler.start()          # rank_at(0), before the first epoch
        for epoch in range(epochs):
            train_one_epoch()
            scheduler.step()       # the rank of the next epoch

    ``policy`` turns each scheduled rank into the layers' ranks (:mod:`drift_policy.rank_policies`:
    ``"uniform"``, the paper's and the default; ``"relative"``; ``"energy"`` or an
    :class:`~drift_policy.EnergyRanks` with its final share); :attr:`rank` stays the
    scheduled value, :func:`drift_policy.ranks` reports what each layer holds.

    To resume, construct it again and call ``load_state_dict`` instead of ``start()`` (the
    model's own state dict carries the layers' ranks, so nothing is re-split). ``step()`` on
    a scheduler that was neither started nor loaded raises :class:`ScheduleError`: the first
    epoch would otherwise train at whatever rank the model had.
    """

    def __init__(
        self,
        model: nn.Module,
        schedule: RankSchedule,
        optimizer: OptimizerArg = NOT_GIVEN,
        method: Literal["modulation", "lora"] = "modulation",
        moments: Literal["project", "reset"] = "project",
        policy: str | RankPolicy = "uniform",
    ) -> None:
        self.policy = get_rank_policy(policy)
        if not isinstance(schedule, RankSchedule):
            raise ScheduleError(f"RankScheduler: schedule must be a RankSchedule, got {schedule!r}")
        if method not in ("modulation", "lora"):
            raise ScheduleError(
                f"RankScheduler: method must be 'modulation' or 'lora', got {method!r}"
            )
        if method == "lora":
            layers = lora_layers(model)
            top = max((layer.max_rank for _, layer in layers), default=0)
            if not layers:
                raise ScheduleError(
                    "RankScheduler: method='lora' but the model holds no LoRA layer"
                )
        else:
            top = max_rank(model)
        if schedule.r_max > top:
            raise ScheduleError(
                f"RankScheduler: schedule r_max={schedule.r_max} is above the model's largest "
                f"layer rank {top}"
            )
        self.model = model
        self.schedule = schedule
        self.optimizer = optimizer
        self.method = method
        self.moments = moments
        self.epoch = 0
        self.rank = schedule.rank_at(0)
        self.started = False

    def _apply(self, rank: int) -> None:
        sched = self.schedule
        targets = self.policy.layer_ranks(self.model, rank, sched.r_max, sched.r_min)
        if self.method == "lora":
            layers = lora_layers(self.model)
            if any(layer.current_rank != targets[n] for n, layer in layers):
                set_lora_rank(self.model, targets, self.optimizer)
            return
        set_rank(self.model, targets, optimizer=self.optimizer, moments=self.moments)

    def start(self) -> int:
        """Set the current epoch's rank (``rank_at(0)`` for a new scheduler) on the model;
        returns it. Call once, before the first epoch of a fresh run."""
        self.rank = self.schedule.rank_at(self.epoch)
        self._apply(self.rank)
        self.started = True
        return self.rank

    def step(self) -> int:
        """Advance one epoch; returns the rank now set."""
        if not self.started:
            raise ScheduleError(
                "RankScheduler.step(): the scheduler was not started; call scheduler.start() "
                "before the first epoch (or load_state_dict(...) to resume a run)"
            )
        self.epoch += 1
        rank = self.schedule.rank_at(self.epoch)
        if rank != self.rank:
            self._apply(rank)
        self.rank = rank
        return rank

    def state_dict(self) -> dict[str, object]:
        return {"epoch": self.epoch, "rank": self.rank, "policy": self.policy.state()}

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Resume at ``state["epoch"]``; the model's layers are restored from its own state
        dict, so nothing is re-split here (and ``start()`` is not needed). A state saved
        under another rank policy is refused (a state without one was saved as uniform)."""
        saved = state.get("policy", UniformRanks().state())
        if saved != self.policy.state():
            raise ScheduleError(
                f"RankScheduler.load_state_dict: the state was saved with rank policy {saved}, "
                f"this scheduler has {self.policy.state()}"
            )
        epoch = int(state["epoch"])  # type: ignore[call-overload]
        self.epoch = epoch
        self.rank = self.schedule.rank_at(epoch)
        self.started = True


def schedule_values(schedule: RankSchedule, epochs: int | None = None) -> list[int]:
    """``[rank_at(0), ..., rank_at(epochs)]`` (default: through ``total_epochs``)."""
    last = schedule.total_epochs if epochs is None else epochs
    return [schedule.rank_at(i) for i in range(last + 1)]
