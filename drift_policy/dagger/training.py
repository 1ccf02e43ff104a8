"""The learner's training side of a run: the policy with its adapter plan, the optimizer, the
EMA, the rank scheduler, the random-number generators and the training clock."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from drift_policy import RankScheduler, trainable_count
from drift_policy.dagger import resume
from drift_policy.dagger.actor import policy_actor, to_torch
from drift_policy.dagger.adapters import Structure, plan_for
from drift_policy.dagger.config import DaggerConfig
from drift_policy.dagger.metrics import TrainClock
from drift_policy.dagger.optimizer import make_optimizer, parameter_order
from drift_policy.dagger.rollout import Actor
from drift_policy.dagger.windows import WindowSampler
from drift_policy.diffusion import EMA


class Trainer:
    """Trains ``policy`` (its sub-module ``adapt`` carries the adapter) as ``config`` says.

    A fresh run calls :meth:`start`; a resumed one :meth:`restore` with what
    :meth:`state_dict` saved. The clock counts training compute only: optimizer steps with
    their EMA updates (``clock.batch()``) and rank changes (``clock.extra()``).
    """

    def __init__(
        self, config: DaggerConfig, policy: nn.Module, adapt: str, device: torch.device
    ) -> None:
        self.config = config
        self.policy = policy
        self.adapt = adapt
        self.device = device
        self.plan = plan_for(config, self.module, adapt)
        self.clock = TrainClock(device)
        self.rng = np.random.default_rng(config.seed)
        self.train_gen = torch.Generator(device=device).manual_seed(config.seed)
        self.act_gen = torch.Generator(device=device).manual_seed(config.seed + 1)
        self.optimizer: torch.optim.Optimizer | None = None
        self.scheduler: RankScheduler | None = None
        self.ema: EMA | None = None

    @property
    def module(self) -> nn.Module:
        """The adapted sub-module (the U-Net of a diffusion policy)."""
        return self.policy.get_submodule(self.adapt) if self.adapt else self.policy

    # -- life cycle ---------------------------------------------------------------------

    def start(self, structure: Structure) -> None:
        """A fresh run: build the structure, a new optimizer, EMA and started scheduler."""
        cfg = self.config
        self.plan.build(self.module, structure)
        self.optimizer = make_optimizer(self.policy, cfg.lr, cfg.fused_adam)
        if cfg.ema_power is not None:
            self.ema = EMA(self.policy, power=cfg.ema_power)
        self.scheduler = self.plan.make_scheduler(self.module, self.optimizer)
        if self.scheduler is not None:
            self.scheduler.start()

    def state_dict(self) -> dict[str, Any]:
        assert self.optimizer is not None
        return {
            "policy": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "optimizer_order": parameter_order(self.optimizer, self.policy),
            "scheduler": None if self.scheduler is None else self.scheduler.state_dict(),
            "ema": None if self.ema is None else self.ema.state_dict(),
            "rng": resume.rng_state(self.rng, self._generators()),
            "clock_total": self.clock.total,
        }

    def restore(self, structure: Structure, saved: dict[str, Any]) -> None:
        """A resumed run: rebuild the recorded structure, then load every state."""
        cfg = self.config
        self.plan.build(self.module, structure)
        self.policy.load_state_dict(saved["policy"])  # restores every layer's rank too
        self.optimizer = make_optimizer(
            self.policy, cfg.lr, cfg.fused_adam, saved["optimizer_order"]
        )
        self.optimizer.load_state_dict(saved["optimizer"])
        if saved["scheduler"] is not None:
            self.scheduler = self.plan.make_scheduler(self.module, self.optimizer)
            assert self.scheduler is not None
            self.scheduler.load_state_dict(saved["scheduler"])
        if cfg.ema_power is not None:
            self.ema = EMA(self.policy, power=cfg.ema_power)
            self.ema.load_state_dict(saved["ema"])
        resume.set_rng_state(saved["rng"], self.rng, self._generators())
        self.clock.total = saved["clock_total"]

    def _generators(self) -> dict[str, torch.Generator]:
        return {"train": self.train_gen, "act": self.act_gen}

    # -- training -----------------------------------------------------------------------

    def train(self, sampler: WindowSampler, epochs: float) -> dict[str, Any]:
        """``epochs`` passes over the sampler's windows; the unit's training statistics."""
        assert self.optimizer is not None
        cfg = self.config
        self.policy.train()
        batches = max(1, math.ceil(epochs * len(sampler) / cfg.batch_size))
        start_total = self.clock.total
        losses = []
        for _ in range(batches):
            batch = sampler.sample(cfg.batch_size, self.rng)
            tensors = {
                "obs": to_torch(batch["obs"], self.device),  # type: ignore[arg-type]
                "action": torch.as_tensor(batch["action"]).to(self.device),
            }
            with self.clock.batch():
                self.optimizer.zero_grad(set_to_none=True)
                loss = self.policy.compute_loss(tensors, generator=self.train_gen)
                loss.backward()
                self.optimizer.step()
                if self.ema is not None:
                    self.ema.update(self.policy)
            value = float(loss.detach())
            if not math.isfinite(value):
                raise FloatingPointError(f"training loss became {value}")
            losses.append(value)
        times = self.clock.take_batch_times()
        return {
            "batches": batches,
            "batch_time_sum_s": float(sum(times)),
            "mbt_s": float(np.mean(times)),
            "loss": float(np.mean(losses)),
            "train_time_s": self.clock.total - start_total,
        }

    def end_epoch(self) -> None:
        """After an offline epoch: the scheduler's next rank (timed as training compute)."""
        if self.scheduler is not None:
            with self.clock.extra():
                self.scheduler.step()

    def to_online(self) -> Structure | None:
        """The switch to online adaptation (timed); the module's new structure if it changed."""
        assert self.optimizer is not None
        with self.clock.extra():
            return self.plan.to_online(self.module, self.optimizer)

    # -- reading ------------------------------------------------------------------------

    def rank(self) -> int:
        """The trainable rank now: the largest layer's (its full rank for full-rank
        training)."""
        return self.plan.rank(self.module)

    def trainable(self) -> int:
        return trainable_count(self.policy)

    def actor(self, generator: torch.Generator) -> Actor:
        """The acting policy (the EMA's average when there is one) as an actor."""
        policy = self.ema.averaged if self.ema is not None else self.policy
        return policy_actor(policy, self.device, generator)
