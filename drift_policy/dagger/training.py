"""The learner's training side of a run: the policy with its adapter plan, the optimizer, the
EMA, the rank scheduler and the random-number generators.

Its training passes and rank changes return what they did as values (:class:`UnitFigures`,
:class:`Change`): the optimizer steps' times and loss, the seconds of training compute a change
took. The runner sums them into the run's records; nothing is carried between calls.

Under several processes (:class:`~drift_policy.dagger.world.World`) the policy trains through
a DistributedDataParallel wrapper (:mod:`drift_policy.distributed`), rebuilt after every change
of the trainable tensors (rank changes, LoRA injection and re-injection, the switch to online
adaptation, the QR variant's re-orthonormalisation after every step) on every process at
once. Every process draws the same global batch of windows (the sampler's generator is the
same everywhere) and trains on its contiguous shard; the diffusion noise and timesteps come
from a generator of its own, so the shards are not correlated. DDP averages the shards'
gradients, so N processes compute what one process would (in distribution; exactly, up to
float reduction, for a loss without randomness).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from drift_policy import EMA, RankScheduler, distributed, trainable_count
from drift_policy.dagger import resume
from drift_policy.dagger.actor import policy_actor, to_torch
from drift_policy.dagger.adapters import Structure, plan_for
from drift_policy.dagger.config import DaggerConfig
from drift_policy.dagger.metrics import Stopwatch, UnitFigures
from drift_policy.dagger.optimizer import make_optimizer, parameter_order
from drift_policy.dagger.rollout import Actor
from drift_policy.dagger.windows import WindowSampler
from drift_policy.dagger.world import World


class LossModule(nn.Module):
    """``policy.compute_loss`` as a module's forward, so that DDP (which hooks ``forward``)
    sees the training pass."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(
        self, batch: dict[str, Any], generator: torch.Generator, options: dict[str, Any]
    ) -> torch.Tensor:
        return self.policy.compute_loss(batch, generator=generator, **options)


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


def _check_loss_keywords(policy: nn.Module, keywords: tuple[str, ...], algo: str) -> None:
    """Refuse, before anything trains, a policy whose ``compute_loss`` lacks a keyword the
    algorithm passes (DSR's ``timestep_share``)."""
    if not keywords:
        return
    parameters = inspect.signature(policy.compute_loss).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return
    missing = [k for k in keywords if k not in parameters]
    if missing:
        raise ValueError(
            f"{algo} passes {missing} to the policy's compute_loss, which "
            f"{type(policy).__name__}.compute_loss does not take (drift_policy.diffusion."
            "DiffusionPolicy does)"
        )


@dataclasses.dataclass(frozen=True)
class Change:
    """A change of the trainable tensors (the scheduler's next rank, the switch to online
    adaptation): the seconds of training compute it took on this process (the change and its
    fresh DDP wrapper), and the adapted module's new structure if that changed."""

    seconds: float
    structure: Structure | None = None


class Trainer:
    """Trains ``policy`` (its sub-module ``adapt`` carries the adapter) as ``config`` says.

    A fresh run calls :meth:`start`; a resumed one :meth:`restore` with what
    :meth:`state_dict` saved. Only training compute is timed: the optimizer steps with their
    EMA updates (:meth:`train`'s figures) and the rank changes (:class:`Change`).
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
        _check_loss_keywords(policy, self.plan.loss_keywords, config.algo)
        self.rng = np.random.default_rng(config.seed)
        train_seed = self.world.generator_seed(config.seed)
        self.train_gen = torch.Generator(device=device).manual_seed(train_seed)
        self.act_gen = torch.Generator(device=device).manual_seed(config.seed + 1)
        self.optimizer: torch.optim.Optimizer | None = None
        self.scheduler: RankScheduler | None = None
        self.ema: EMA | None = None
        self.replica: nn.Module | None = None  # the DDP wrapper (several processes only)
        self.updates = 0  # optimizer steps taken (the learning-rate warmup counts them)
        # Keywords of compute_loss the structure asks for (DSR's timestep_share online).
        self.loss_options: dict[str, Any] = {}

    @property
    def module(self) -> nn.Module:
        """The adapted sub-module (the U-Net of a diffusion policy)."""
        return self.policy.get_submodule(self.adapt) if self.adapt else self.policy

    # -- life cycle ---------------------------------------------------------------------

    def start(self, structure: Structure) -> None:
        """A fresh run: build the structure, a new optimizer, EMA and started scheduler."""
        cfg = self.config
        self.plan.build(self.module, structure)
        self._follow(structure)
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
            "updates": self.updates,
        }

    def restore(self, structure: Structure, saved: dict[str, Any]) -> None:
        """A resumed run: rebuild the recorded structure, then load every state."""
        cfg = self.config
        if "updates" not in saved and cfg.lr_warmup_steps > 0:
            raise ValueError(
                "the checkpoint does not count its optimizer steps (saved before the "
                f"learning-rate warmup existed): it cannot resume with lr_warmup_steps="
                f"{cfg.lr_warmup_steps}"
            )
        self.plan.build(self.module, structure)
        self._follow(structure)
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
        self.updates = saved.get("updates", 0)
        self._wrap()

    def _follow(self, structure: Structure) -> None:
        """The loss keywords of ``structure``: only those it sets, so that any policy's
        ``compute_loss(batch, generator)`` serves the algorithms that set none."""
        share = structure.timestep_share
        self.loss_options = {} if share is None else {"timestep_share": share}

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

    def train(self, sampler: WindowSampler, epochs: float) -> UnitFigures:
        """``epochs`` passes over the sampler's windows (each batch: this process's shard of
        the global batch). Returns this process's figures: the batch count, the optimizer
        steps' times and the mean loss of its shards (:meth:`UnitFigures.over` makes them
        the run's)."""
        assert self.optimizer is not None
        cfg = self.config
        self.policy.train()
        batches = max(1, math.ceil(epochs * len(sampler) / cfg.batch_size))
        shard = self.world.shard(cfg.batch_size) if self.world.distributed else None
        losses, seconds = [], 0.0
        for _ in range(batches):
            batch = sampler.sample(cfg.batch_size, self.rng, shard)
            tensors = {
                "obs": to_torch(batch["obs"], self.device),  # type: ignore[arg-type]
                "action": torch.as_tensor(batch["action"]).to(self.device),
            }
            with Stopwatch(self.device) as watch:
                self.optimizer.zero_grad(set_to_none=True)
                if self.replica is not None:
                    loss = self.replica(tensors, self.train_gen, self.loss_options)
                else:
                    loss = self.policy.compute_loss(
                        tensors, generator=self.train_gen, **self.loss_options
                    )
                loss.backward()
                self._set_lr()
                self.optimizer.step()
                self.updates += 1
                if self.plan.after_step(self.module, self.optimizer):
                    self._wrap()
                if self.ema is not None:
                    self.ema.update(self.policy)
            seconds += watch.seconds
            value = float(loss.detach())
            if not math.isfinite(value):
                raise FloatingPointError(f"training loss became {value}")
            losses.append(value)
        return UnitFigures(batches, seconds, float(np.mean(losses)))

    def _set_lr(self) -> None:
        """The learning rate of the next step, in every param group (rank changes add
        groups): ``lr`` after the warmup, ``lr * (k + 1) / warmup`` at step ``k`` before."""
        assert self.optimizer is not None
        warmup = self.config.lr_warmup_steps
        if warmup == 0:
            return
        lr = self.config.lr * min(1.0, (self.updates + 1) / warmup)
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def end_epoch(self) -> Change:
        """After an offline epoch: the scheduler's next rank (timed as training compute)."""
        if self.scheduler is None:
            return Change(0.0)
        with Stopwatch(self.device) as watch:
            self.scheduler.step()
            self._wrap()
        return Change(watch.seconds)

    def to_online(self) -> Change:
        """The switch to online adaptation (timed as training compute), with the module's new
        structure if it changed."""
        assert self.optimizer is not None
        with Stopwatch(self.device) as watch:
            structure = self.plan.to_online(self.module, self.optimizer)
            if not self.plan.keeps_scheduler:
                self.scheduler = None
            self._wrap()
        if structure is not None:
            self._follow(structure)
        return Change(watch.seconds, structure)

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
