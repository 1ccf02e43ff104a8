"""What each algorithm does to the adapted module, as one plan object per life cycle.

A plan owns the adapter's life cycle: the structure a fresh run starts with, the rank
scheduler of the bootstrapping phase (or none), what follows every optimizer step, what
changes at the switch to online adaptation, and the trainable rank reported in the metrics.

=============================== ================== ==========================================
plan                            algorithms         life cycle
=============================== ================== ==========================================
:class:`FullRank`               bc, hg-dagger      plain layers, full rank throughout
:class:`Modulated`              drift-dagger       rank modulation from the start; the
                                                   scheduler lowers the rank after every
                                                   offline epoch, or (``decay="none"``) r_min
                                                   is set at the switch
:class:`LoRAAtSwitch`           drift-dagger-lora  plain offline; LoRA adapters of rank r_min
                                                   injected at the switch (the paper's D(L))
:class:`LoRAScheduled`          drift-dagger-lora- LoRA from the start at r_max, merged and
                                sched              re-injected at every scheduled rank change
                                                   (or, ``decay="none"``, at r_min at the
                                                   switch): D(LR)
:class:`Reorthonormalized`      drift-dagger-qr    :class:`Modulated`, and after every
                                                   optimizer step each factored layer's ``u``
                                                   and ``vh`` orthonormal again (QR)
:class:`ModulatedThenLoRA`      drift-dagger-mplo  :class:`Modulated` offline; at the switch
                                                   plain layers with the trained weights and
                                                   LoRA adapters of rank r_min (MPLO)
:class:`FinalStepsOnline`       drift-dagger-dsr   :class:`Modulated`; from the switch the loss
                                                   draws the diffusion timesteps from the
                                                   final :data:`DSR_SHARE` of the denoising
                                                   steps (DSR)
:class:`QLoRAScheduled`         qlora-dagger       :class:`LoRAScheduled` over a base stored
                                                   in NF4 (:mod:`drift_policy.qlora`)
=============================== ================== ==========================================

The structure (:class:`Structure`) is what a checkpoint records to rebuild the module before
loading its state: which adapter it holds, the LoRA rank it was injected at, and the share of
the diffusion timesteps the loss draws from.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch
from torch import nn

from drift_policy import (
    RankSchedule,
    RankScheduler,
    demodulate,
    inject_lora,
    lora_layers,
    max_rank,
    modulate,
    modulated_layers,
    reorthonormalize,
    set_lora_rank,
    set_rank,
)
from drift_policy.dagger.algorithms import Adapter, PlanName
from drift_policy.qlora import inject_qlora
from drift_policy.rank_policies import RankPolicy, get_rank_policy

if TYPE_CHECKING:
    from drift_policy.dagger.config import DaggerConfig


#: The share of the denoising steps DSR trains online: the final 10 %, the paper's.
DSR_SHARE = 0.1


@dataclasses.dataclass(frozen=True)
class Structure:
    """Which adapter the adapted module holds (``lora_rank``: the rank LoRA was injected at;
    under a per-layer rank policy each layer's own rank comes from the checkpoint), and
    ``timestep_share``: the share of the diffusion timesteps, from the clean end, that the
    loss draws from (None: all; the policy's ``compute_loss(..., timestep_share=)``)."""

    adapter: Adapter = "none"
    lora_rank: int | None = None
    timestep_share: float | None = None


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

    #: Whether the bootstrapping phase's scheduler stays after the switch (its state in the
    #: checkpoints); False where the switch leaves no layer it could schedule.
    keeps_scheduler = True
    #: Keywords of the policy's ``compute_loss`` the plan's structures may set.
    loss_keywords: tuple[str, ...] = ()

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
        elif structure.adapter == "qlora":
            assert structure.lora_rank is not None
            inject_qlora(module, structure.lora_rank, alpha=self.config.lora_alpha)

    def make_scheduler(
        self, module: nn.Module, optimizer: torch.optim.Optimizer
    ) -> RankScheduler | None:
        """The bootstrapping phase's rank scheduler (not started), or None."""
        return None

    def after_step(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> bool:
        """What follows every optimizer step (timed with it); True if it replaced trainable
        tensors (a DDP wrapper is then rebuilt)."""
        return False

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


def _lora_rank(module: nn.Module) -> int | None:
    """The largest LoRA rank of ``module``, or None if it holds no LoRA layer."""
    adapters = lora_layers(module)
    return max(layer.current_rank for _, layer in adapters) if adapters else None


def _lora_at_r_min(
    plan: AdapterPlan, module: nn.Module, optimizer: torch.optim.Optimizer
) -> Structure:
    """LoRA adapters of rank r_min on the plain layers of ``module`` (the optimizer's weights
    leave it, the adapters enter it with fresh state)."""
    r_min = plan.config.r_min
    inject_lora(module, r_min, alpha=plan.config.lora_alpha, optimizer=optimizer)
    # Each layer's own rank, read from the fresh adapters (whose weights are the plain ones;
    # under the uniform policy nothing changes); the checkpoint's rank buffers restore them.
    set_lora_rank(module, plan._terminal(module, plan.full_rank), optimizer=optimizer)
    return Structure("lora", r_min)


class LoRAAtSwitch(AdapterPlan):
    """Full rank offline, LoRA adapters of rank r_min from the switch on (D(L))."""

    def to_online(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> Structure | None:
        return _lora_at_r_min(self, module, optimizer)

    def rank(self, module: nn.Module) -> int:
        rank = _lora_rank(module)
        return self.full_rank if rank is None else rank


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


class Reorthonormalized(Modulated):
    """D(RR) with each factored layer's ``u`` and ``vh`` orthonormal again after every
    optimizer step (the appendix's QR: :func:`drift_policy.reorthonormalize`, which keeps the
    effective weight up to rounding and carries the optimizer's moments over)."""

    def after_step(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> bool:
        return bool(reorthonormalize(module, optimizer=optimizer))


class ModulatedThenLoRA(Modulated):
    """Rank modulation offline (the scheduler's decay), then at the switch plain layers with
    the trained weights and LoRA adapters of rank r_min (the appendix's MPLO)."""

    keeps_scheduler = False  # the switch leaves no rank-modulated layer to schedule

    def to_online(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> Structure | None:
        # Full rank first (the optimizer then holds each layer's weight Parameter), plain
        # layers holding those Parameters, then the adapters in their place.
        set_rank(module, max_rank(module), optimizer=optimizer)
        demodulate(module)
        return _lora_at_r_min(self, module, optimizer)

    def rank(self, module: nn.Module) -> int:
        rank = _lora_rank(module)
        return super().rank(module) if rank is None else rank


class FinalStepsOnline(Modulated):
    """D(RR) whose online training draws the diffusion timesteps from the final
    :data:`DSR_SHARE` of the denoising steps, those nearest the clean action (the appendix's
    DSR)."""

    loss_keywords = ("timestep_share",)

    def to_online(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> Structure | None:
        super().to_online(module, optimizer)
        return Structure("modulation", timestep_share=DSR_SHARE)


class QLoRAScheduled(LoRAScheduled):
    """D(LR) over a base stored in NF4, quantised again at every merge (the appendix's
    QLoRA; :mod:`drift_policy.qlora`)."""

    def start(self) -> Structure:
        return Structure("qlora", self.config.r_max or self.full_rank)


#: Each plan by its name in :class:`~drift_policy.dagger.algorithms.Algorithm`.
PLANS: dict[PlanName, type[AdapterPlan]] = {
    "full-rank": FullRank,
    "modulated": Modulated,
    "lora-at-switch": LoRAAtSwitch,
    "lora-scheduled": LoRAScheduled,
    "reorthonormalized": Reorthonormalized,
    "modulated-then-lora": ModulatedThenLoRA,
    "final-steps-online": FinalStepsOnline,
    "qlora-scheduled": QLoRAScheduled,
}


def plan_for(config: DaggerConfig, module: nn.Module, name: str = "") -> AdapterPlan:
    """The plan of ``config.algo`` for ``module`` (the plain module, before any adapter)."""
    return PLANS[config.algorithm.plan](config, full_rank(module, name))
