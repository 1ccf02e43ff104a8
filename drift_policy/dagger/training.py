"""The learner's training side of a run: the policy with its adapter plan, the optimizer, the
EMA, the rank scheduler, the random-number generators and the training clock.

Under several processes (:class:`~drift_policy.dagger.world.World`) the policy trains through
a DistributedDataParallel wrapper (:mod:`drift_policy.distributed`), rebuilt after every change
of the trainable tensors (rank changes, LoRA injection and re-injection, the switch to online
adaptation) on every process at once. Every process draws the same global batch of windows
(the sampler's generator is the same everywhere) and trains on its contiguous shard; the
diffusion noise and timesteps come from a generator of its own, so the shards are not
correlated. DDP averages the shards' gradients, so N processes compute what one process would
(in distribution; exactly, up to float reduction, for a loss without randomness).
"""

from __future__ import annotations

import contextlib
import inspect
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from drift_policy import RankScheduler, distributed, trainable_count
from drift_policy.dagger import resume
from drift_policy.dagger.actor import policy_actor, to_torch
from drift_policy.dagger.adapters import Structure, plan_for
from drift_policy.dagger.config import DaggerConfig
from drift_policy.dagger.metrics import TrainClock
from drift_policy.dagger.optimizer import make_optimizer, parameter_order
from drift_policy.dagger.rollout import Actor
from drift_policy.dagger.windows import WindowSampler
from drift_policy.dagger.world import World
from drift_policy.diffusion import EMA


class LossModule(nn.Module):
    """``policy.compute_loss`` as a module's forward, so that DDP (which hooks ``forward``)
    sees the training pass."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, Any], generator: torch.Generator) -> torch.Tensor:
        return self.policy.compute_loss(batch, generator=generator)


def ddp_settings(device: torch.device) -> dict[str, Any]:
    """The loop's DDP settings: this process's device, and no buffer broadcast at every
    forward (the buffers, normaliser statistics and frozen weight parts, are equal on every
    process; a new wrapper still syncs them from process 0 when it is built)."""
    settings: dict[str, Any] = {"device_ids": [device.index]} if device.type == "cuda" else {}
    if "forward_sync_buffers" in inspect.signature(DistributedDataParallel).parameters:
        settings["forward_sync_buffers"] = False
    else:  # torch before forward_sync_buffers: no broadcast at init either (equal anyway)
        settings["broadcast_buffers"] = False
    return settings


class Trainer:
    """Trains ``policy`` (its sub-module ``adapt`` carries the adapter) as ``config`` says.

    A fresh run calls :meth:`start`; a resumed one :meth:`restore` with what
    :meth:`state_dict` saved. The clock counts training compute only: optimizer steps with
    their EMA updates (``clock.batch()``) and rank changes (``clock.extra()``).
    """

    def __init__(
        self,
        config: DaggerConfig,
        policy: nn.Module,
        adapt: str,
        device: torch.device,
        world: World | None = None,
    ) -> None:
        self.config = config
        self.policy = policy
        self.adapt = adapt
        self.device = device
        self.world = World.single() if world is None else world
        self.world.shard_size(config.batch_size)  # refuse a batch that does not divide
        self.plan = plan_for(config, self.module, adapt)
        self.clock = TrainClock(device)
        self.rng = np.random.default_rng(config.seed)
        train_seed = self.world.generator_seed(config.seed)
        self.train_gen = torch.Generator(device=device).manual_seed(train_seed)
        self.act_gen = torch.Generator(device=device).manual_seed(config.seed + 1)
        self.optimizer: torch.optim.Optimizer | None = None
        self.scheduler: RankScheduler | None = None
        self.ema: EMA | None = None
        self.replica: nn.Module | None = None  # the DDP wrapper (several processes only)
        self._unit: dict[str, Any] = {}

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
        self._wrap()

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
        self._wrap()

    def _wrap(self) -> None:
        """Build the DDP wrapper (several processes), or a fresh one if the trainable tensors
        changed since the last: on every process at the same point."""
        if not self.world.distributed:
            return
        if self.replica is None:
            self.replica = distributed.wrap(LossModule(self.policy), **ddp_settings(self.device))
        else:
            self.replica = distributed.rewrap(self.replica)

    def process_generator_state(self) -> torch.Tensor:
        """This process's training generator state (a checkpoint holds every process's)."""
        return self.train_gen.get_state()

    def set_process_generator_state(self, state: torch.Tensor) -> None:
        self.train_gen.set_state(state)

    def _generators(self) -> dict[str, torch.Generator]:
        return {"train": self.train_gen, "act": self.act_gen}

    # -- training -----------------------------------------------------------------------

    def train(self, sampler: WindowSampler, epochs: float) -> dict[str, Any]:
        """``epochs`` passes over the sampler's windows (each batch: this process's shard of
        the global batch); the unit's batch count and mean loss (this process's: the
        records take :meth:`unit_stats`)."""
        assert self.optimizer is not None
        cfg = self.config
        self.policy.train()
        batches = max(1, math.ceil(epochs * len(sampler) / cfg.batch_size))
        shard = self.world.shard(cfg.batch_size) if self.world.distributed else None
        start_total = self.clock.total
        losses = []
        for _ in range(batches):
            batch = sampler.sample(cfg.batch_size, self.rng, shard)
            tensors = {
                "obs": to_torch(batch["obs"], self.device),  # type: ignore[arg-type]
                "action": torch.as_tensor(batch["action"]).to(self.device),
            }
            with self.clock.batch():
                self.optimizer.zero_grad(set_to_none=True)
                if self.replica is not None:
                    loss = self.replica(tensors, self.train_gen)
                else:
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
        self._unit = {
            "batches": batches,
            "batch_time_sum_s": float(sum(times)),
            "loss": float(np.mean(losses)),
            "train_time_s": self.clock.total - start_total,
            "extra_s": self._unit.get("extra_s", 0.0),
            "start_total": self._unit.get("start_total", start_total),
        }
        return {"batches": batches, "loss": self._unit["loss"]}

    def unit_stats(self) -> dict[str, Any]:
        """The training figures of the unit (epoch or iteration) since the last call, over
        every process in one reduction: batch times and training time of the slowest process
        (MAX), the loss averaged over the processes' shards; the clock's total becomes the
        unit's start plus the slowest process's training and rank-change time, on every
        process alike."""
        unit, self._unit = self._unit, {}
        local = [unit["batch_time_sum_s"], unit["train_time_s"], unit["extra_s"], unit["loss"]]
        (batch_sum, train_time, extra, _), (_, _, _, loss) = self.world.max_and_mean(local)
        if self.world.distributed:
            self.clock.total = unit["start_total"] + train_time + extra
        return {
            "batches": unit["batches"],
            "batch_time_sum_s": batch_sum,
            "mbt_s": batch_sum / unit["batches"],
            "loss": loss,
            "train_time_s": train_time,
        }

    @contextlib.contextmanager
    def _change(self) -> Iterator[None]:
        """A change of the trainable tensors, timed as training compute with the fresh DDP
        wrapper it needs, and noted for :meth:`unit_stats`."""
        self._unit.setdefault("start_total", self.clock.total)
        before = self.clock.total
        with self.clock.extra():
            yield
            self._wrap()
        self._unit["extra_s"] = self._unit.get("extra_s", 0.0) + self.clock.total - before

    def end_epoch(self) -> None:
        """After an offline epoch: the scheduler's next rank (timed as training compute)."""
        if self.scheduler is not None:
            with self._change():
                self.scheduler.step()

    def to_online(self) -> Structure | None:
        """The switch to online adaptation (timed); the module's new structure if it changed."""
        assert self.optimizer is not None
        with self._change():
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
