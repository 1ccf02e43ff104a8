"""What each algorithm does to the adapted module, as one plan object per kind of adapter.

A plan owns the adapter's life cycle: the structure a fresh run starts with, the rank
scheduler of the bootstrapping phase (or none), what changes at the switch to online
adaptation, and the trainable rank reported in the metrics.

============================ ================== =============================================
plan                         algorithms         life cycle
============================ ================== =============================================
:class:`FullRank`            bc, hg-dagger      plain layers, full rank throughout
:class:`Modulated`           drift-dagger       rank modulation from the start; the scheduler
                                                lowers the rank after every offline epoch, or
                                                (``decay="none"``) r_min is set at the switch
:class:`LoRAAtSwitch`        drift-dagger-lora  plain offline; LoRA adapters of rank r_min
                                                injected at the switch (the paper's D(L))
:class:`LoRAScheduled`       drift-dagger-lora- LoRA from the start at r_max, merged and
                             sched              re-injected at every scheduled rank change (or,
                                                ``decay="none"``, at r_min at the switch): D(LR)
============================ ================== =============================================

The structure (:class:`Structure`) is what a checkpoint records to rebuild the module before
loading its state: which adapter it holds, and the LoRA rank it was injected at.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch
from torch import nn

from drift_policy import (
    RankSchedule,
    RankScheduler,
    inject_lora,
    lora_layers,
    max_rank,
    modulate,
    modulated_layers,
    set_lora_rank,
    set_rank,
)
from drift_policy.dagger.algorithms import Adapter
from drift_policy.rank_policies import RankPolicy, get_rank_policy

if TYPE_CHECKING:
    from drift_policy.dagger.config import DaggerConfig


@dataclasses.dataclass(frozen=True)
class Structure:
    """Which adapter the adapted module holds (``lora_rank``: the rank LoRA was injected at;
    under a per-layer rank policy each layer's own rank comes from the checkpoint)."""

    adapter: Adapter = "none"
    lora_rank: int | None = None


def full_rank(module: nn.Module, name: str = "") -> int:
    """The largest full rank of ``module``'s Conv1d layers, from their weight shapes: a weight
    ``(C_out, C_in / groups, k)`` seen as a ``C_out x (C_in / groups * k)`` matrix."""
    ranks = [
        min(m.weight.shape[0], m.weight[0].numel())
        for m in module.modules()
        if isinstance(m, nn.Conv1d)
    ]
    if not ranks:
        raise ValueError(f"the module {name!r} holds no Conv1d layer to adapt")
    return max(ranks)


class AdapterPlan:
    """The life cycle of the adapted module; this base keeps plain layers at full rank."""

    def __init__(self, config: DaggerConfig, top: int) -> None:
        self.config = config
        self.full_rank = top
        self.scheduled = config.algorithm.scheduled and config.decay != "none"
        self.policy: RankPolicy = get_rank_policy(config.rank_policy, config.final_share)

    def start(self) -> Structure:
        """The structure of a fresh run's module."""
        return Structure()

    def build(self, module: nn.Module, structure: Structure) -> None:
        """Give a plain module the recorded structure (before its state is loaded)."""
        if structure.adapter == "modulation":
            modulate(module)
        elif structure.adapter == "lora":
            assert structure.lora_rank is not None
            inject_lora(module, structure.lora_rank, alpha=self.config.lora_alpha)

    def make_scheduler(
        self, module: nn.Module, optimizer: torch.optim.Optimizer
    ) -> RankScheduler | None:
        """The bootstrapping phase's rank scheduler (not started), or None."""
        return None

    def to_online(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> Structure | None:
        """The switch from bootstrapping to online adaptation; the new structure if it
        changed."""
        return None

    def rank(self, module: nn.Module) -> int:
        """The trainable rank now: the largest layer's."""
        return self.full_rank

    def _terminal(self, module: nn.Module, top: int) -> dict[str, int]:
        """Each layer's rank at r_min under the rank policy (the unscheduled switch)."""
        r_max = self.config.r_max or top
        r_min = min(self.config.r_min, r_max)
        return self.policy.layer_ranks(module, r_min, r_max, r_min)

    def _schedule(self, top: int) -> RankSchedule:
        cfg = self.config
        r_max = cfg.r_max or top
        return RankSchedule(
            cfg.decay,  # type: ignore[arg-type]
            r_max=r_max,
            r_min=min(cfg.r_min, r_max),
            total_epochs=cfg.offline_epochs,
            tau=cfg.tau if cfg.decay in ("sigmoid", "exponential") else None,
            full_rank_margin=cfg.full_rank_margin,
        )


class FullRank(AdapterPlan):
    """Plain layers at full rank throughout (bc, hg-dagger)."""


class Modulated(AdapterPlan):
    """Rank modulation (drift-dagger, the paper's D(RR))."""

    def start(self) -> Structure:
        return Structure("modulation")

    def make_scheduler(
        self, module: nn.Module, optimizer: torch.optim.Optimizer
    ) -> RankScheduler | None:
        if not self.scheduled:
            return None
        schedule = self._schedule(max_rank(module))
        return RankScheduler(module, schedule, optimizer=optimizer, policy=self.policy)

    def to_online(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> Structure | None:
        if not self.scheduled:
            set_rank(module, self._terminal(module, max_rank(module)), optimizer=optimizer)
        return None

    def rank(self, module: nn.Module) -> int:
        return max(layer.current_rank for _, layer in modulated_layers(module))


class LoRAAtSwitch(AdapterPlan):
    """Full rank offline, LoRA adapters of rank r_min from the switch on (D(L))."""

    def to_online(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> Structure | None:
        r_min = self.config.r_min
        # The plain weights leave the optimizer, the adapters enter it with fresh state.
        inject_lora(module, r_min, alpha=self.config.lora_alpha, optimizer=optimizer)
        # Each layer's own rank, read from the fresh adapters (whose weights are the plain ones;
        # under the uniform policy nothing changes); the checkpoint's rank buffers restore them.
        set_lora_rank(module, self._terminal(module, self.full_rank), optimizer=optimizer)
        return Structure("lora", r_min)

    def rank(self, module: nn.Module) -> int:
        adapters = lora_layers(module)
        if adapters:
            return max(layer.current_rank for _, layer in adapters)
        return self.full_rank


class LoRAScheduled(LoRAAtSwitch):
    """LoRA from the start, merged and re-injected at every scheduled rank (D(LR))."""

    def start(self) -> Structure:
        return Structure("lora", self.config.r_max or self.full_rank)

    def make_scheduler(
        self, module: nn.Module, optimizer: torch.optim.Optimizer
    ) -> RankScheduler | None:
        if not self.scheduled:
            return None
        top = max(layer.max_rank for _, layer in lora_layers(module))
        schedule = self._schedule(top)
        return RankScheduler(
            module, schedule, optimizer=optimizer, method="lora", policy=self.policy
        )

    def to_online(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> Structure | None:
        if not self.scheduled:
            set_lora_rank(module, self._terminal(module, self.full_rank), optimizer=optimizer)
        return None


def plan_for(config: DaggerConfig, module: nn.Module, name: str = "") -> AdapterPlan:
    """The plan of ``config.algo`` for ``module`` (the plain module, before any adapter)."""
    algorithm = config.algorithm
    top = full_rank(module, name)
    if algorithm.adapter == "modulation":
        return Modulated(config, top)
    if algorithm.adapter == "lora":
        return LoRAScheduled(config, top) if algorithm.scheduled else LoRAAtSwitch(config, top)
    return FullRank(config, top)
