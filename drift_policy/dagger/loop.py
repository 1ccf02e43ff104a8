"""DRIFT-DAgger and its baselines (Algorithm 1 of the paper), resumable.

    runner = DaggerRunner(config, policy, env, expert, demos, online_store, obs_names,
                          run_dir="runs/x", make_eval_envs=lambda: gym.vector.SyncVectorEnv(...))
    summary = runner.run()

**Offline bootstrapping.** Behaviour cloning on the demonstrations for ``offline_epochs``
epochs (an epoch: as many batches as the data holds valid windows, divided by the batch
size). With the rank scheduler (``drift-dagger``, ``drift-dagger-lora-sched``) the trainable
rank is set after every epoch by the decay function; without one (``decay="none"``) it is set
to ``r_min`` at the switch. ``drift-dagger-lora`` injects LoRA adapters of rank ``r_min`` at
the switch.

**Online adaptation.** For each of ``online_iterations`` iterations: one rollout (the expert
alone for ``bc``; otherwise the learner, with the expert gate), recorded whole into the online
store (failed rollouts too: their expert-labelled steps are data), then training on the whole
dataset (offline and online episodes) for ``online_epochs`` epochs. Training windows only
ever have expert labels as targets (:mod:`drift_policy.dagger.windows`).

**Metrics.** One JSON line per epoch and per iteration in ``run_dir/metrics.jsonl``
(:mod:`drift_policy.dagger.metrics`); evaluations of the learner alone on fixed seeds after
bootstrapping, every ``eval_every`` iterations and after the last one; ``summary.json`` at the
end. The cumulative training time counts training compute only: the optimizer steps (forward,
backward, update, EMA update) and rank changes, not batch assembly, rollouts, evaluations or
resets.

**Resume.** After every epoch and iteration the runner checkpoints (atomically) the policy,
its EMA, the optimizer, the scheduler, the random-number generators, the counters and clocks,
the number of online episodes and of metrics lines. Constructed again with the same
arguments, ``run()`` continues after the last complete epoch or iteration: it cuts the online
store back to the checkpoint's episode count (an episode appended after the checkpoint is
dropped and recorded again, identically) and the metrics file to its line count, so a run
killed at any moment ends with the same dataset as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from drift_policy.dagger import checkpoint as ckpt
from drift_policy.dagger.algorithms import get_algorithm
from drift_policy.dagger.gate import ExpertGate
from drift_policy.dagger.metrics import MetricsLog, TrainClock, summarize
from drift_policy.dagger.rollout import Expert, RolloutConfig, evaluate, run_rollout
from drift_policy.dagger.store import EpisodeSource, EpisodeStore, read_episode
from drift_policy.dagger.windows import WindowSampler
from drift_policy.diffusion.ema import EMA
from drift_policy.lora import inject_lora, lora_layers
from drift_policy.modulation.layer import Resplit
from drift_policy.modulation.modulate import (
    max_rank,
    modulate,
    modulated_layers,
    set_rank,
    trainable_count,
)
from drift_policy.modulation.spec import LayerSpec
from drift_policy.optim import rebind_optimizer
from drift_policy.schedules import DECAYS, RankSchedule, RankScheduler

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"
SUMMARY = "summary.json"


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
    """Everything that defines a run (the examples' presets fill it in)."""

    algo: str = "drift-dagger"
    offline_epochs: int = 100
    online_iterations: int = 100
    batch_size: int = 256
    lr: float = 1e-4
    online_epochs: float = 1.0  # passes over the whole dataset after each rollout
    r_min: int = 256
    r_max: int | None = None  # None: the adapted module's largest layer rank
    decay: str = "sigmoid"  # a RankSchedule decay, or "none" (r_min at the switch)
    tau: float | None = 0.5
    full_rank_margin: int = 0
    lora_alpha: float = 1.0
    gate: ExpertGate = dataclasses.field(default_factory=ExpertGate)
    takeover_steps: int = 16
    gate_reference: str | None = None
    eval_every: int = 20  # online iterations between evaluations (0: only at the end)
    eval_episodes: int = 50
    eval_seed: int = 100_000  # evaluation episode k: reset(seed=eval_seed + k)
    eval_after_offline: bool = True
    rollout_seed: int = 10_000  # online rollout j (from 1): reset(seed=rollout_seed + j)
    ema_power: float | None = 0.75  # None: no EMA (the learner acts with its own weights)
    seed: int = 0
    device: str = "cpu"
    fused_adam: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        get_algorithm(self.algo)
        for name in ("offline_epochs", "batch_size", "r_min", "takeover_steps", "eval_episodes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"DaggerConfig: {name} must be an int >= 1, got {value!r}")
        for name in ("online_iterations", "eval_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"DaggerConfig: {name} must be an int >= 0, got {value!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"DaggerConfig: lr must be > 0, got {self.lr!r}")
        if not (self.online_epochs > 0 and math.isfinite(self.online_epochs)):
            raise ValueError(f"DaggerConfig: online_epochs must be > 0, got {self.online_epochs!r}")
        if self.decay != "none" and self.decay not in DECAYS:
            raise ValueError(f"DaggerConfig: decay must be 'none' or one of {DECAYS}")
        if not isinstance(self.gate, ExpertGate):
            raise ValueError(f"DaggerConfig: gate must be an ExpertGate, got {self.gate!r}")

    @property
    def algorithm(self):
        return get_algorithm(self.algo)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["gate"] = dataclasses.asdict(self.gate)
        return out


def to_torch(obs: Mapping[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    """Numpy observation batches to tensors; images (B, T, H, W, C) uint8 become
    (B, T, C, H, W)."""
    out = {}
    for key, value in obs.items():
        tensor = torch.as_tensor(np.ascontiguousarray(value))
        if tensor.dim() == 5 and tensor.dtype == torch.uint8 and tensor.shape[-1] in (1, 3, 4):
            tensor = tensor.permute(0, 1, 4, 2, 3)
        out[key] = tensor.to(device)
    return out


def _lora_changes(model: nn.Module, before: dict[str, nn.Parameter]) -> list[Resplit]:
    """What injecting LoRA replaced in each layer: its weight by the two adapters."""
    changes = []
    for name, layer in lora_layers(model):
        if name in before:
            changes.append(
                Resplit(
                    layer,
                    name,
                    layer.max_rank,
                    layer.current_rank,
                    {"weight": before[name]},
                    layer.trainable_tensors(),
                )
            )
    return changes


class DaggerRunner:
    """One run of one algorithm (see the module docstring).

    Args:
        config: the run's settings.
        policy: the learner, e.g. :class:`drift_policy.diffusion.DiffusionPolicy`: an
            ``nn.Module`` with ``compute_loss(batch, generator)``,
            ``predict_action(obs, generator)``, ``obs_horizon``, ``pred_horizon``,
            ``action_horizon`` and, optionally, ``fit_normalizer(windows)`` (called once, on
            the demonstrations, at the start of a fresh run).
        env: the environment of the online rollouts (a Gymnasium env with a Box action
            space); ``expert`` acts in it (``reset()``, ``act()``).
        demos: the offline demonstrations (read once).
        online: where online rollouts go; emptied at the start of a fresh run.
        obs_names: policy observation key -> stored (flat) observation name.
        run_dir: checkpoint, metrics and summary.
        make_eval_envs: builds the vector env of the evaluations (one sub-env per parallel
            episode); None: no evaluation.
        adapt: attribute path of the sub-module that rank modulation or LoRA adapts
            (``"noise_net"``, the U-Net); ``""``: the whole policy.
    """

    def __init__(
        self,
        config: DaggerConfig,
        policy: nn.Module,
        env: gym.Env,
        expert: Expert,
        demos: EpisodeSource,
        online: EpisodeStore,
        obs_names: Mapping[str, str],
        run_dir: str | Path,
        make_eval_envs: Callable[[], gym.vector.VectorEnv] | None = None,
        adapt: str = "noise_net",
    ) -> None:
        self.config = config
        self.algorithm = config.algorithm
        self.device = torch.device(config.device)
        self.policy = policy.to(self.device)
        self.adapt = adapt
        self.full_rank = self._module_max_rank()  # checks that there is something to adapt
        self.env, self.expert = env, expert
        self.demos, self.online = demos, online
        self.obs_names = dict(obs_names)
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.make_eval_envs = make_eval_envs
        self._eval_envs: gym.vector.VectorEnv | None = None
        self.metrics = MetricsLog(self.run_dir / METRICS)
        self.clock = TrainClock(self.device)
        self.rng = np.random.default_rng(config.seed)
        self.train_gen = torch.Generator(device=self.device).manual_seed(config.seed)
        self.act_gen = torch.Generator(device=self.device).manual_seed(config.seed + 1)
        self.sampler = WindowSampler(policy.obs_horizon, policy.pred_horizon, policy.action_horizon)
        self.rollout_config = RolloutConfig(
            obs_names=self.obs_names,
            obs_horizon=policy.obs_horizon,
            gate=config.gate,
            takeover_steps=config.takeover_steps,
            gate_reference=config.gate_reference,
        )
        self.state: dict[str, Any] = {}
        self.optimizer: torch.optim.Optimizer | None = None
        self.scheduler: RankScheduler | None = None
        self.ema: EMA | None = None

    # -- structure ----------------------------------------------------------------------

    @property
    def module(self) -> nn.Module:
        return self.policy.get_submodule(self.adapt) if self.adapt else self.policy

    def _new_optimizer(self, order: list[list[str]] | None = None) -> torch.optim.Optimizer:
        """Adam over the policy's parameters; ``order`` (parameter names per group, as
        :meth:`_optimizer_order` saved them) rebuilds a checkpointed optimizer's layout, so
        that its saved state lands on the same tensors (rank changes reorder parameters)."""
        kwargs: dict[str, Any] = {"lr": self.config.lr}
        if self.config.fused_adam:
            kwargs["fused"] = True
        if order is None:
            return torch.optim.Adam(self.policy.parameters(), **kwargs)
        params = dict(self.policy.named_parameters())
        missing = [n for group in order for n in group if n not in params]
        if missing:
            raise ValueError(f"the checkpoint's optimizer holds unknown parameters {missing[:5]}")
        return torch.optim.Adam([{"params": [params[n] for n in g]} for g in order], **kwargs)

    def _optimizer_order(self) -> list[list[str]]:
        assert self.optimizer is not None
        names = {id(p): n for n, p in self.policy.named_parameters()}
        return [[names[id(p)] for p in g["params"]] for g in self.optimizer.param_groups]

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

    def _build(self, structure: dict[str, Any]) -> None:
        """Give the adapted module the structure a checkpoint recorded (or the start's)."""
        if structure["adapter"] == "modulation":
            modulate(self.module)
        elif structure["adapter"] == "lora":
            inject_lora(self.module, structure["lora_rank"], alpha=self.config.lora_alpha)

    def _start_structure(self) -> dict[str, Any]:
        algo, cfg = self.algorithm, self.config
        if algo.adapter == "modulation":
            return {"adapter": "modulation"}
        if algo.adapter == "lora" and algo.scheduled:
            return {"adapter": "lora", "lora_rank": cfg.r_max or self.full_rank}
        return {"adapter": "none"}

    def _module_max_rank(self) -> int:
        """The largest full rank of the adapted module's Conv1d layers (before any adapter)."""
        ranks = [
            LayerSpec.from_layer(m, n).max_rank
            for n, m in self.module.named_modules()
            if isinstance(m, nn.Conv1d)
        ]
        if not ranks:
            raise ValueError(f"the module {self.adapt!r} holds no Conv1d layer to adapt")
        return max(ranks)

    def _make_scheduler(self) -> RankScheduler | None:
        algo = self.algorithm
        if not algo.scheduled or self.config.decay == "none":
            return None
        if algo.adapter == "modulation":
            return RankScheduler(
                self.module, self._schedule(max_rank(self.module)), optimizer=self.optimizer
            )
        top = max(layer.max_rank for _, layer in lora_layers(self.module))
        return RankScheduler(
            self.module, self._schedule(top), optimizer=self.optimizer, method="lora"
        )

    def _switch_to_online(self) -> None:
        """At the end of bootstrapping: r_min without a scheduler, or inject LoRA."""
        algo, cfg = self.algorithm, self.config
        with self.clock.extra():
            if algo.adapter == "modulation" and self.scheduler is None:
                set_rank(self.module, cfg.r_min, optimizer=self.optimizer)
            elif algo.adapter == "lora" and not algo.scheduled:
                before = {
                    n: m.weight for n, m in self.module.named_modules() if isinstance(m, nn.Conv1d)
                }
                inject_lora(self.module, cfg.r_min, alpha=cfg.lora_alpha)
                assert self.optimizer is not None
                rebind_optimizer(
                    self.optimizer, _lora_changes(self.module, before), moments="reset"
                )
                self.state["structure"] = {"adapter": "lora", "lora_rank": cfg.r_min}

    def rank(self) -> int:
        """The trainable rank now: the largest layer's (its full rank for full-rank
        training)."""
        if self.algorithm.adapter == "modulation":
            return max(layer.current_rank for _, layer in modulated_layers(self.module))
        adapters = lora_layers(self.module)
        if adapters:
            return max(layer.current_rank for _, layer in adapters)
        return self.full_rank

    # -- data ---------------------------------------------------------------------------

    def _add_episode(self, source: EpisodeSource, index: int) -> int:
        obs, actions, labels = read_episode(source, index, self.obs_names)
        self.sampler.add_episode(obs, actions, labels)
        return int(labels.sum())

    def _torch_batch(self, batch: dict[str, Any]) -> dict[str, Any]:
        return {
            "obs": to_torch(batch["obs"], self.device),
            "action": torch.as_tensor(batch["action"]).to(self.device),
        }

    # -- the actor ----------------------------------------------------------------------

    def _acting_policy(self) -> nn.Module:
        return self.ema.averaged if self.ema is not None else self.policy

    def actor(self, generator: torch.Generator) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
        policy = self._acting_policy()

        def act(obs: dict[str, np.ndarray]) -> np.ndarray:
            was_training = policy.training
            policy.eval()
            with torch.no_grad():
                chunk = policy.predict_action(to_torch(obs, self.device), generator=generator)
            policy.train(was_training)
            return chunk.detach().cpu().numpy()

        return act

    # -- training -----------------------------------------------------------------------

    def _train(self, epochs: float) -> dict[str, Any]:
        """``epochs`` passes over the current windows; returns the unit's training stats."""
        assert self.optimizer is not None
        self.policy.train()
        batches = max(1, math.ceil(epochs * len(self.sampler) / self.config.batch_size))
        start_total = self.clock.total
        losses = []
        for _ in range(batches):
            batch = self._torch_batch(self.sampler.sample(self.config.batch_size, self.rng))
            with self.clock.batch():
                self.optimizer.zero_grad(set_to_none=True)
                loss = self.policy.compute_loss(batch, generator=self.train_gen)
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

    def _evaluate(self) -> dict[str, Any]:
        if self.make_eval_envs is None:
            return {}
        if self._eval_envs is None:
            self._eval_envs = self.make_eval_envs()
        cfg = self.config
        generator = torch.Generator(device=self.device).manual_seed(cfg.eval_seed)
        seeds = [cfg.eval_seed + k for k in range(cfg.eval_episodes)]
        result = evaluate(
            self._eval_envs, self.actor(generator), seeds, self.obs_names, self.policy.obs_horizon
        )
        return {
            "eval_success_rate": result.success_rate,
            "eval_duration_mean": result.duration_mean,
            "eval_duration_std": result.duration_std,
            "eval_successes": [bool(s) for s in result.successes],
            "eval_durations": [int(d) for d in result.durations],
        }

    # -- checkpoints --------------------------------------------------------------------

    def _checkpoint(self) -> None:
        assert self.optimizer is not None
        state = {
            "config": self.config.to_dict(),
            "state": self.state,
            "policy": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "optimizer_order": self._optimizer_order(),
            "scheduler": None if self.scheduler is None else self.scheduler.state_dict(),
            "ema": None if self.ema is None else self.ema.state_dict(),
            "rng": ckpt.rng_state(self.rng, {"train": self.train_gen, "act": self.act_gen}),
            "clock_total": self.clock.total,
            "online_episodes": len(self.online),
            "metrics_lines": len(self.metrics),
        }
        ckpt.save_atomically(state, self.run_dir / CHECKPOINT)

    def _restore(self, saved: dict[str, Any]) -> None:
        if saved["config"] != self.config.to_dict():
            changed = sorted(
                k for k in saved["config"] if saved["config"][k] != self.config.to_dict().get(k)
            )
            raise ValueError(
                f"{self.run_dir} holds a checkpoint of a run with other settings ({changed}); "
                "use another run folder"
            )
        self.state = saved["state"]
        self._build(self.state["structure"])
        # A new scheduler sets its first rank at construction: make it before the policy's
        # state (which restores every layer's saved rank), and bind the optimizer after.
        self.scheduler = self._make_scheduler() if saved["scheduler"] is not None else None
        self.policy.load_state_dict(saved["policy"])
        self.optimizer = self._new_optimizer(saved["optimizer_order"])
        self.optimizer.load_state_dict(saved["optimizer"])
        if self.scheduler is not None:
            self.scheduler.optimizer = self.optimizer
            self.scheduler.load_state_dict(saved["scheduler"])
        if self.config.ema_power is not None:
            self.ema = EMA(self.policy, power=self.config.ema_power)
            self.ema.load_state_dict(saved["ema"])
        ckpt.set_rng_state(saved["rng"], self.rng, {"train": self.train_gen, "act": self.act_gen})
        self.clock.total = saved["clock_total"]
        count = saved["online_episodes"]
        if len(self.online) < count:
            raise ValueError(
                f"the online store holds {len(self.online)} episodes, the checkpoint {count}"
            )
        if len(self.online) > count:
            self.online.truncate(count)
        self.metrics.truncate(saved["metrics_lines"])
        for index in range(count):
            self._add_episode(self.online, index)

    def _fresh_start(self) -> None:
        self.policy.train()
        if hasattr(self.policy, "fit_normalizer"):
            windows = self.sampler.gather(np.arange(len(self.sampler)))
            self.policy.fit_normalizer({"obs": windows["obs"], "action": windows["action"]})
        structure = self._start_structure()
        self._build(structure)
        self.optimizer = self._new_optimizer()
        if self.config.ema_power is not None:
            self.ema = EMA(self.policy, power=self.config.ema_power)
        self.scheduler = self._make_scheduler()
        if len(self.online):
            self.online.truncate(0)
        if self.metrics.path.exists():
            self.metrics.truncate(0)
        self.state = {
            "structure": structure,
            "epochs_done": 0,
            "iterations_done": 0,
            "labels_online": 0,
            "interventions_total": 0,
            "online_successes": 0,
            "online_failures": 0,
        }

    # -- the run ------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Bootstrapping, then online adaptation, resuming from a checkpoint if there is one;
        returns the summary (also written to ``run_dir/summary.json``)."""
        cfg = self.config
        ckpt.remove_stale_temporaries(self.run_dir / CHECKPOINT)
        labels_offline = sum(self._add_episode(self.demos, i) for i in range(len(self.demos)))
        if len(self.sampler) == 0:
            raise ValueError("the demonstrations hold no valid training window")
        saved = ckpt.load(self.run_dir / CHECKPOINT)
        if saved is None:
            self._fresh_start()
        else:
            self._restore(saved)
        self.state["labels_offline"] = labels_offline
        try:
            self._offline_phase()
            self._online_phase()
        finally:
            if self._eval_envs is not None:
                self._eval_envs.close()
                self._eval_envs = None
        summary = summarize(self.metrics.read())
        summary["config"] = cfg.to_dict()
        (self.run_dir / SUMMARY).write_text(json.dumps(summary, indent=2) + "\n")
        return summary

    def _record(self, record: dict[str, Any]) -> None:
        s = self.state
        record.update(
            algo=self.config.algo,
            rank=self.rank(),
            trainable=trainable_count(self.policy),
            ct_s=self.clock.total,
            labels_offline=s["labels_offline"],
            labels_online=s["labels_online"],
            windows=len(self.sampler),
            interventions_total=s["interventions_total"],
            online_successes=s["online_successes"],
            online_failures=s["online_failures"],
        )
        self.metrics.append(record)

    def _offline_phase(self) -> None:
        cfg = self.config
        start = self.state["epochs_done"]
        bar = tqdm(
            total=cfg.offline_epochs,
            initial=start,
            desc=f"{cfg.algo} offline",
            unit="epoch",
            disable=not cfg.progress,
        )
        for epoch in range(start + 1, cfg.offline_epochs + 1):
            rank_trained = self.rank()
            stats = self._train(1.0)
            if self.scheduler is not None:
                with self.clock.extra():
                    self.scheduler.step()
            if epoch == cfg.offline_epochs:
                self._switch_to_online()
            record = {"stage": "offline", "epoch": epoch, "rank_trained": rank_trained, **stats}
            if epoch == cfg.offline_epochs and cfg.eval_after_offline:
                record.update(self._evaluate())
            self.state["epochs_done"] = epoch
            self._record(record)
            self._checkpoint()
            bar.update(1)
            bar.set_postfix(loss=f"{stats['loss']:.4f}", rank=self.rank())
        bar.close()

    def _online_phase(self) -> None:
        cfg = self.config
        start = self.state["iterations_done"]
        bar = tqdm(
            total=cfg.online_iterations,
            initial=start,
            desc=f"{cfg.algo} online",
            unit="iter",
            disable=not cfg.progress,
        )
        for iteration in range(start + 1, cfg.online_iterations + 1):
            seed = cfg.rollout_seed + iteration
            mode = "gated" if self.algorithm.gated else "expert"
            episode = run_rollout(
                self.env,
                seed,
                mode,
                self.rollout_config,
                actor=self.actor(self.act_gen) if mode == "gated" else None,
                expert=self.expert,
            )
            episode.attrs["iteration"] = iteration
            self.online.append(episode)
            self.sampler.add_episode(
                {k: episode.observations[n] for k, n in self.obs_names.items()},
                episode.actions,
                episode.is_expert_label,
            )
            s = self.state
            s["labels_online"] += episode.expert_labels
            s["interventions_total"] += int(episode.attrs["interventions"])
            s["online_successes" if episode.success else "online_failures"] += 1
            rank_trained = self.rank()
            stats = self._train(cfg.online_epochs)
            record = {
                "stage": "online",
                "iteration": iteration,
                "rank_trained": rank_trained,
                **stats,
                "rollout_seed": seed,
                "rollout_steps": len(episode),
                "rollout_success": episode.success,
                "rollout_labels": episode.expert_labels,
                "rollout_interventions": int(episode.attrs["interventions"]),
                "rollout_cosine_mean": episode.attrs["cosine_mean"],
                "rollout_distance_mean": episode.attrs["distance_mean"],
            }
            last = iteration == cfg.online_iterations
            if last or (cfg.eval_every and iteration % cfg.eval_every == 0):
                record.update(self._evaluate())
            s["iterations_done"] = iteration
            self._record(record)
            self._checkpoint()
            bar.update(1)
            bar.set_postfix(
                loss=f"{stats['loss']:.4f}",
                labels=s["labels_online"],
                sr=record.get("eval_success_rate", "-"),
            )
        bar.close()
