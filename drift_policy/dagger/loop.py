"""DRIFT-DAgger and its baselines (Algorithm 1 of the paper), resumable.

    runner = DaggerRunner(config, policy, env, expert, demos, online_store, obs_names,
                          run_dir="runs/x", make_eval_envs=lambda: gym.vector.SyncVectorEnv(...))
    summary = runner.run()

**Offline bootstrapping.** Behaviour cloning on the demonstrations for ``offline_epochs``
epochs (an epoch: as many batches as the data holds valid windows, divided by the batch
size). What happens to the trainable rank is the algorithm's adapter plan
(:mod:`drift_policy.dagger.adapters`): the scheduler lowers it after every epoch, or it is set
at the switch to online adaptation.

**Online adaptation.** For each of ``online_iterations`` iterations: one rollout (the expert
alone for ``bc``; otherwise the learner, with the expert gate), recorded whole into the online
store (failed rollouts too: their expert-labelled steps are data), then training on the whole
dataset (offline and online episodes) for ``online_epochs`` epochs. Training windows only
ever have expert labels as targets (:mod:`drift_policy.dagger.windows`).

**Metrics.** One JSON line per epoch and per iteration in ``run_dir/metrics.jsonl``
(:mod:`drift_policy.dagger.metrics`); evaluations of the learner alone on the seeds of
``eval_split`` (:mod:`drift_policy.dagger.seeds`) after bootstrapping, every ``eval_every``
iterations and after the last one; ``summary.json`` at the end. The cumulative training time
counts training compute only: the optimizer steps (forward, backward, update, EMA update) and
rank changes, not batch assembly, rollouts, evaluations or resets.

**Resume.** After every epoch and iteration the runner checkpoints the run
(:mod:`drift_policy.dagger.resume`). Constructed again with the same arguments, ``run()``
continues after the last complete epoch or iteration, bit for bit as if never interrupted.

**Several processes** (``world``, :mod:`drift_policy.dagger.world`; ``torchrun``). Training
is data-parallel (:mod:`drift_policy.dagger.training`): the config's batch is the global
batch, split evenly. Every rank change, LoRA injection and the switch to online adaptation
happens on every process, followed by a fresh DDP wrapper. Process 0 runs the online
rollouts (the expert gate is sequential by nature) and appends them to the store; the
episode reaches every other process by a broadcast before the next training pass (no shared
filesystem needed for it). Evaluations are split across the processes by waves (one reset of
the vector env each, its sampling noise seeded by its first seed) and gathered: the same
outcomes as one process on the same seeds. CT and MBT are those of the slowest process (a MAX
over the processes once per epoch or iteration); process 0 writes the metrics, checkpoints
(with every process's training generator) and the summary, whose ``world_size`` says how
many processes trained. To resume, every process reads the checkpoint, the demonstrations and
the online store (one machine, or a filesystem shared by the machines): kill the whole job
and start the same command, with the same number of processes.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from drift_policy.dagger import resume, seeds
from drift_policy.dagger.config import DaggerConfig
from drift_policy.dagger.evaluation import evaluate_waves
from drift_policy.dagger.metrics import MetricsLog, UnitFigures, duration_fields, summarize
from drift_policy.dagger.rollout import Actor, Expert, RolloutConfig, run_rollout
from drift_policy.dagger.state import RunState
from drift_policy.dagger.store import EpisodeSource, EpisodeStore, RolloutEpisode, read_episode
from drift_policy.dagger.training import Trainer
from drift_policy.dagger.windows import WindowSampler
from drift_policy.dagger.world import World

METRICS = "metrics.jsonl"
SUMMARY = "summary.json"


#: What the loop records of every part of a run in the summary's ``sessions``.
SESSION_FIELDS = ("torch_threads", "cpus", "loadavg_at_start", "world_size", "backend")


def _session(world: World, provenance: Mapping[str, Any]) -> dict[str, Any]:
    """The machine a run (or a resumed part of it) trains on (process 0's), and what the
    application said about it."""
    return {
        "torch_threads": torch.get_num_threads(),
        "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "loadavg_at_start": list(os.getloadavg()),
        "world_size": world.size,
        "backend": world.backend,
        **provenance,
    }


def _check_provenance(provenance: Mapping[str, Any] | None) -> dict[str, Any]:
    """A copy of ``provenance`` as JSON values (as the summary will hold them), its keys
    strings that do not shadow the loop's own session fields; a clear error otherwise."""
    if provenance is None:
        return {}
    if not isinstance(provenance, Mapping):
        raise TypeError(
            f"DaggerRunner: provenance must be a mapping, got {type(provenance).__name__}"
        )
    values = dict(provenance)
    bad_keys = [k for k in values if not isinstance(k, str)]
    if bad_keys:
        raise ValueError(f"DaggerRunner: provenance keys must be strings, got {bad_keys!r}")
    taken = sorted(set(values) & set(SESSION_FIELDS))
    if taken:
        raise ValueError(
            f"DaggerRunner: provenance keys {taken} are the loop's own session fields "
            f"{list(SESSION_FIELDS)}; name them otherwise"
        )
    try:
        return json.loads(json.dumps(values, allow_nan=False))
    except (TypeError, ValueError) as error:
        raise ValueError(
            f"DaggerRunner: provenance must hold JSON values (it goes into summary.json): {error}"
        ) from None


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
        progress: show progress bars (display only: not a setting of the run).
        log: where to say what the run is doing (resuming, evaluating); None: silent.
        world: the processes of the run (several: data-parallel training, see the module
            docstring); None: this process alone. Only process 0 shows progress and logs.
        provenance: what the application records about this part of the run (git commit,
            uncommitted changes, package versions, CPU model, ...): JSON values, merged
            into its entry of the summary's ``sessions`` beside the loop's own
            :data:`SESSION_FIELDS`. A resumed part records its own.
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
        progress: bool = True,
        log: Callable[[str], None] | None = None,
        world: World | None = None,
        provenance: Mapping[str, Any] | None = None,
    ) -> None:
        self.provenance = _check_provenance(provenance)
        self.config = config
        self.world = World.single() if world is None else world
        self.device = self.world.device(config.device)
        self.policy = policy.to(self.device)
        self.trainer = Trainer(config, self.policy, adapt, self.device, self.world)
        self.env, self.expert = env, expert
        self.demos, self.online = demos, online
        self.obs_names = dict(obs_names)
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.make_eval_envs = make_eval_envs
        self._eval_envs: gym.vector.VectorEnv | None = None
        main = self.world.is_main
        self.progress, self.log = progress and main, log if main else None
        self.metrics = MetricsLog(self.run_dir / METRICS)
        self.sampler = WindowSampler(policy.obs_horizon, policy.pred_horizon, policy.action_horizon)
        self.rollout_config = RolloutConfig(
            obs_names=self.obs_names,
            obs_horizon=policy.obs_horizon,
            gate=config.gate,
            takeover_steps=config.takeover_steps,
            gate_reference=config.gate_reference,
        )
        self.state: RunState | None = None

    def rank(self) -> int:
        """The trainable rank now (the largest layer's)."""
        return self.trainer.rank()

    def actor(self, generator: torch.Generator) -> Actor:
        """The acting policy (the EMA's average when there is one) as an actor."""
        return self.trainer.actor(generator)

    # -- the run ------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Bootstrapping, then online adaptation, resuming from a checkpoint if there is one;
        returns the summary (also written to ``run_dir/summary.json``)."""
        if self.world.is_main:
            resume.remove_stale_temporaries(self.run_dir / resume.CHECKPOINT)
        labels_offline = sum(self._add_episode(self.demos, i) for i in range(len(self.demos)))
        if len(self.sampler) == 0:
            raise ValueError("the demonstrations hold no valid training window")
        saved = resume.load(self.run_dir / resume.CHECKPOINT)
        self.state = self._fresh_start() if saved is None else self._resume(saved)
        self.state.labels_offline = labels_offline
        self.state.sessions.append(_session(self.world, self.provenance))
        try:
            self._offline_phase(self.state)
            self._online_phase(self.state)
        finally:
            if self._eval_envs is not None:
                self._eval_envs.close()
                self._eval_envs = None
        summary = None
        if self.world.is_main:
            summary = summarize(self.metrics.read())
            summary["world_size"] = self.world.size
            summary["config"] = self.config.to_dict()
            summary["sessions"] = self.state.sessions
            (self.run_dir / SUMMARY).write_text(json.dumps(summary, indent=2) + "\n")
        return self.world.broadcast(summary)

    def restore(self) -> bool:
        """Load the run's checkpoint (policy, optimizer, EMA and counters) without training:
        the trained policy of a finished run, to film or evaluate it. Every process calls it
        (as on resuming). False if the run has no checkpoint."""
        saved = resume.load(self.run_dir / resume.CHECKPOINT)
        if saved is None:
            return False
        self.state = self._resume(saved, say=False)
        return True

    def _say(self, message: str) -> None:
        if self.log is not None:
            self.log(message)

    def _add_episode(self, source: EpisodeSource, index: int) -> int:
        obs, actions, labels = read_episode(source, index, self.obs_names)
        self.sampler.add_episode(obs, actions, labels)
        return int(labels.sum())

    def _fresh_start(self) -> RunState:
        self.policy.train()
        if hasattr(self.policy, "fit_normalizer"):
            windows = self.sampler.gather(np.arange(len(self.sampler)))
            self.policy.fit_normalizer({"obs": windows["obs"], "action": windows["action"]})
        structure = self.trainer.plan.start()
        self.trainer.start(structure)
        if self.world.is_main:
            if len(self.online):
                self.online.truncate(0)
            if self.metrics.path.exists():
                self.metrics.truncate(0)
        return RunState(structure)

    def _resume(self, saved: dict[str, Any], say: bool = True) -> RunState:
        resume.check_config(saved["config"], self.config.to_dict(), self.run_dir)
        resume.check_world_size(saved, self.world.size, self.run_dir)
        state = RunState.from_dict(saved["state"])
        if "ct_s" not in saved["state"]:  # written before the run state held the time
            state.ct_s = float(saved["trainer"]["clock_total"])
        self.trainer.restore(state.structure, saved["trainer"])
        if "train_generators" in saved:  # every process's own noise stream
            self.trainer.set_process_generator_state(saved["train_generators"][self.world.rank])
        if self.world.is_main:
            resume.cut_back(self.online, self.metrics, saved)
        self.world.barrier()  # the store is cut back before anyone reads it
        for index in range(saved["online_episodes"]):
            self._add_episode(self.online, index)
        if say:
            self._say(f"resuming {self.run_dir}: {state.describe(self.config)}")
        return state

    def _checkpoint(self, state: RunState) -> None:
        generators = self.world.gather(self.trainer.process_generator_state())
        if not self.world.is_main:
            return
        contents = {
            "config": self.config.to_dict(),
            "state": state.to_dict(),
            "trainer": self.trainer.state_dict(),
            "online_episodes": len(self.online),
            "metrics_lines": len(self.metrics),
            "world_size": self.world.size,
            "train_generators": generators,
        }
        resume.save_atomically(contents, self.run_dir / resume.CHECKPOINT)

    def _account(self, state: RunState, unit: UnitFigures) -> UnitFigures:
        """The unit's figures over every process (one collective), added to the run's
        cumulative training time."""
        unit = unit.over(self.world)
        state.ct_s += unit.ct_s
        return unit

    def _commit(self, state: RunState, record: dict[str, Any]) -> None:
        """Append the unit's metrics line (with the running totals), then checkpoint
        (process 0 writes both; every process calls this)."""
        record.update(
            algo=self.config.algo,
            rank=self.rank(),
            trainable=self.trainer.trainable(),
            ct_s=state.ct_s,
            labels_offline=state.labels_offline,
            labels_online=state.labels_online,
            windows=len(self.sampler),
            interventions_total=state.interventions_total,
            online_successes=state.online_successes,
            online_failures=state.online_failures,
        )
        if self.world.is_main:
            self.metrics.append(record)
        self._checkpoint(state)

    def evaluate(self) -> dict[str, Any]:
        """The learner alone on the evaluation seeds, a wave (one reset of the vector env)
        at a time, each wave's sampling noise seeded by its first seed, so that the outcomes
        do not depend on which process ran which wave: process k runs waves k, k + N, ...,
        and the outcomes are gathered in seed order."""
        if self.make_eval_envs is None:
            return {}
        cfg = self.config
        eval_seeds = seeds.evaluation_seeds(cfg.eval_split, cfg.eval_episodes)
        self._say(
            f"evaluating the learner alone: {len(eval_seeds)} episodes on the {cfg.eval_split} "
            f"seeds {eval_seeds[0]}-{eval_seeds[-1]}"
            + (f" ({self.world.size} processes)" if self.world.distributed else "")
        )
        if self._eval_envs is None:
            self._eval_envs = self.make_eval_envs()

        def actor_for(first_seed: int) -> Actor:
            return self.actor(torch.Generator(device=self.device).manual_seed(first_seed))

        result = evaluate_waves(
            self._eval_envs, actor_for, eval_seeds, self.obs_names, self.policy.obs_horizon,
            self._eval_envs.num_envs, self.world,
        )  # fmt: skip
        figures = {
            "eval_success_rate": result.success_rate,
            **duration_fields(result.durations, result.successes, "eval_"),
            "eval_split": cfg.eval_split,
            "eval_seeds": list(result.seeds),
            "eval_successes": [bool(s) for s in result.successes],
            "eval_durations": [int(d) for d in result.durations],
        }
        if result.object_in_view is not None:  # the envs count what the camera shows
            figures["eval_object_in_view"] = result.object_in_view
            figures["eval_object_pixels_mean"] = result.object_pixels_mean
        return figures

    # -- the two phases -----------------------------------------------------------------

    def _offline_phase(self, state: RunState) -> None:
        cfg = self.config
        bar = tqdm(
            total=cfg.offline_epochs,
            initial=state.epochs_done,
            desc=f"{cfg.algo} offline",
            unit="epoch",
            disable=not self.progress,
        )
        for epoch in range(state.epochs_done + 1, cfg.offline_epochs + 1):
            rank_trained = self.rank()
            unit = self.trainer.train(self.sampler, 1.0)
            unit = unit.plus_change(self.trainer.end_epoch().seconds)
            last = epoch == cfg.offline_epochs
            if last:
                switch = self.trainer.to_online()
                state.structure = switch.structure or state.structure
                unit = unit.plus_change(switch.seconds)
            unit = self._account(state, unit)
            record = {
                "stage": "offline",
                "epoch": epoch,
                "rank_trained": rank_trained,
                **unit.record(),
            }
            bar.set_postfix(loss=f"{unit.loss:.4f}", rank=self.rank(), refresh=False)
            if last and cfg.eval_after_offline:
                record.update(self.evaluate())
            state.epochs_done = epoch
            self._commit(state, record)
            bar.update(1)
        bar.close()

    def _online_phase(self, state: RunState) -> None:
        cfg = self.config
        bar = tqdm(
            total=cfg.online_iterations,
            initial=state.iterations_done,
            desc=f"{cfg.algo} online",
            unit="iter",
            disable=not self.progress,
        )
        for iteration in range(state.iterations_done + 1, cfg.online_iterations + 1):
            episode = self._rollout(iteration)
            state.labels_online += episode.expert_labels
            state.interventions_total += int(episode.attrs["interventions"])
            if episode.success:
                state.online_successes += 1
            else:
                state.online_failures += 1
            rank_trained = self.rank()
            unit = self._account(state, self.trainer.train(self.sampler, cfg.online_epochs))
            record = {
                "stage": "online",
                "iteration": iteration,
                "rank_trained": rank_trained,
                **unit.record(),
                "rollout_seed": episode.attrs["seed"],
                "rollout_steps": len(episode),
                "rollout_success": episode.success,
                "rollout_labels": episode.expert_labels,
                "rollout_interventions": int(episode.attrs["interventions"]),
                "rollout_cosine_mean": episode.attrs["cosine_mean"],
                "rollout_distance_mean": episode.attrs["distance_mean"],
            }
            if iteration == cfg.online_iterations or (
                cfg.eval_every and iteration % cfg.eval_every == 0
            ):
                record.update(self.evaluate())
            state.iterations_done = iteration
            self._commit(state, record)
            bar.set_postfix(
                loss=f"{unit.loss:.4f}",
                labels=state.labels_online,
                sr=record.get("eval_success_rate", "-"),
                refresh=False,
            )
            bar.update(1)
        bar.close()

    def _rollout(self, iteration: int) -> RolloutEpisode:
        """Online rollout ``iteration`` (process 0 runs it and records it into the store,
        every process gets it by broadcast): added to the training windows."""
        episode = None
        if self.world.is_main:
            gated = self.config.algorithm.gated
            episode = run_rollout(
                self.env,
                seeds.online_seed(self.config.seed, iteration),
                "gated" if gated else "expert",
                self.rollout_config,
                actor=self.actor(self.trainer.act_gen) if gated else None,
                expert=self.expert,
            )
            episode.attrs["iteration"] = iteration
            self.online.append(episode)
        episode = self.world.broadcast(episode)
        self.sampler.add_episode(
            {k: episode.observations[n] for k, n in self.obs_names.items()},
            episode.actions,
            episode.is_expert_label,
        )
        return episode
