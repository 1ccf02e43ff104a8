"""Online rollouts for DAgger, one mode per function: the expert alone, the learner gated by
the expert, the learner alone.

The learner is an *actor*: a callable that maps a batch of observation histories
``{key: (B, obs_horizon, ...)}`` to a batch of action chunks ``(B, n, action_dim)``, executed
open loop one action per step (``n`` = the policy's action horizon) and then re-planned. The
expert is any object with ``reset()`` (called after each ``env.reset``) and ``act()`` (the
action for the env's current state), such as ``drift_envs.make_expert(env)``.

In a gated rollout the expert proposes an action at every learner step (its ``act`` is
called, its action is not executed) and the gate compares the two; when it fires, the expert
acts for ``takeover_steps`` steps (its actions are executed and recorded as expert labels),
then the learner re-plans from the current observations. Every step is recorded, whoever
acted, with ``is_expert_label`` saying whose action it was: the learner's steps are kept as
observation history for the windows that follow them (their actions are never targets).
The info values of :data:`~drift_policy.dagger.store.RECORDED_INFO` are recorded with each
observation where the env reports them (``RolloutEpisode.infos``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, Literal, Protocol

import gymnasium as gym
import numpy as np

from drift_policy.dagger.gate import ExpertGate, GateDecision
from drift_policy.dagger.history import ObservationHistory, batch_of_one, flatten_observation
from drift_policy.dagger.store import RECORDED_INFO, RolloutEpisode

Mode = Literal["expert", "gated", "learner"]
MODES = ("expert", "gated", "learner")
Actor = Callable[[dict[str, np.ndarray]], np.ndarray]


class Expert(Protocol):
    def reset(self) -> None: ...

    def act(self) -> np.ndarray: ...


class ActionScale:
    """Maps actions of a bounded Box space to [-1, 1] per dimension (what the gate compares);
    unbounded dimensions are left as they are."""

    def __init__(self, space: gym.Space) -> None:
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"the DAgger loop needs a Box action space, got {space!r}")
        low = np.asarray(space.low, dtype=np.float64).ravel()
        high = np.asarray(space.high, dtype=np.float64).ravel()
        bounded = np.isfinite(low) & np.isfinite(high) & (high > low)
        self.mid = np.where(bounded, (high + low) / 2, 0.0)
        self.half = np.where(bounded, (high - low) / 2, 1.0)

    def __call__(self, action: np.ndarray) -> np.ndarray:
        return (np.asarray(action, dtype=np.float64).ravel() - self.mid) / self.half


@dataclasses.dataclass
class RolloutConfig:
    """How online rollouts are run and recorded."""

    obs_names: Mapping[str, str]  # policy observation key -> flat observation name
    obs_horizon: int
    gate: ExpertGate | None = None
    takeover_steps: int = 16  # steps the expert keeps control once the gate fires
    gate_reference: str | None = None  # flat observation name of the gate's reference
    max_steps: int | None = None  # cut a rollout after this many steps (None: the env's end)

    def __post_init__(self) -> None:
        if self.takeover_steps < 1:
            raise ValueError(f"takeover_steps must be >= 1, got {self.takeover_steps!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be None or >= 1, got {self.max_steps!r}")


class _Recorder:
    """Steps one env from its reset and keeps every step: observation ``t``, the action
    executed at ``t``, the reward that followed, whether the action was the expert's and the
    recorded info values that came with observation ``t``."""

    def __init__(
        self,
        env: gym.Env,
        seed: int,
        config: RolloutConfig,
        expert: Expert | None,
        on_step: Callable[[gym.Env], None] | None,
    ) -> None:
        self.env, self.config, self.on_step = env, config, on_step
        obs, self.info = env.reset(seed=seed)
        if expert is not None:
            expert.reset()
        self.obs = flatten_observation(obs)
        self.history = ObservationHistory(config.obs_horizon)
        self.history.reset(batch_of_one(self.obs))
        self.steps: list[tuple[dict[str, np.ndarray], np.ndarray, float, bool, dict]] = []
        self.terminated = self.truncated = False
        if on_step is not None:
            on_step(env)

    @property
    def done(self) -> bool:
        limit = self.config.max_steps
        return self.terminated or self.truncated or (limit is not None and len(self.steps) >= limit)

    def plan(self, actor: Actor) -> list[np.ndarray]:
        """The actor's next chunk for the current history, one action per step."""
        return list(np.asarray(actor(self.history.batch(self.config.obs_names)))[0])

    def step(self, action: np.ndarray, label: bool) -> None:
        action = np.asarray(action, dtype=np.float32)
        seen = _recorded_info(self.info)  # the info that came with self.obs
        obs, reward, terminated, truncated, self.info = self.env.step(action)
        self.steps.append((self.obs, action, float(reward), label, seen))
        self.terminated, self.truncated = bool(terminated), bool(truncated)
        self.obs = flatten_observation(obs)
        self.history.push(batch_of_one(self.obs))
        if self.on_step is not None:
            self.on_step(self.env)

    def episode(self, seed: int, mode: str, gate: dict[str, Any]) -> RolloutEpisode:
        keys = self.steps[0][0].keys()
        return RolloutEpisode(
            observations={k: np.stack([s[0][k] for s in self.steps]) for k in keys},
            actions=np.stack([s[1] for s in self.steps]),
            rewards=np.array([s[2] for s in self.steps], dtype=np.float64),
            is_expert_label=np.array([s[3] for s in self.steps], dtype=bool),
            success=bool(self.info.get("is_success", False)),
            attrs={
                "seed": int(seed),
                "mode": mode,
                "terminated": self.terminated,
                "truncated": self.truncated,
                **gate,
            },
            infos={k: np.array([s[4][k] for s in self.steps]) for k in self.steps[0][4]},
        )


def _recorded_info(info: Mapping[str, Any]) -> dict[str, Any]:
    """The values of ``info`` that a rollout records per step (:data:`RECORDED_INFO`)."""
    return {key: info[key] for key in RECORDED_INFO if key in info}


@dataclasses.dataclass
class GateStats:
    """What the gate saw during one rollout."""

    interventions: int = 0
    checks: int = 0
    by_cosine: int = 0
    by_distance: int = 0
    cosines: list[float] = dataclasses.field(default_factory=list)
    distances: list[float] = dataclasses.field(default_factory=list)

    def add(self, decision: GateDecision) -> None:
        self.checks += 1
        self.cosines.append(decision.cosine)
        self.distances.append(decision.distance)
        if decision.fire:
            self.interventions += 1
            self.by_cosine += decision.by_cosine
            self.by_distance += decision.by_distance

    def attrs(self) -> dict[str, Any]:
        cosines, distances = self.cosines, self.distances
        return {
            "interventions": self.interventions,
            "gate_checks": self.checks,
            "fired_by_cosine": self.by_cosine,
            "fired_by_distance": self.by_distance,
            "cosine_min": float(min(cosines)) if cosines else None,
            "cosine_mean": float(np.mean(cosines)) if cosines else None,
            "distance_mean": float(np.mean(distances)) if distances else None,
        }


def _expert_drives(run: _Recorder, expert: Expert) -> None:
    """Every step is the expert's (BC's rollouts, demonstrations)."""
    while not run.done:
        run.step(expert.act(), label=True)


def _learner_drives(run: _Recorder, actor: Actor) -> None:
    """Every step is the learner's, chunk after chunk (evaluation videos)."""
    while not run.done:
        for action in run.plan(actor):
            run.step(action, label=False)
            if run.done:
                break


def _gated(run: _Recorder, actor: Actor, expert: Expert, scale: ActionScale) -> GateStats:
    """The learner drives; at each of its steps the gate compares its action with the
    expert's proposal, and when it fires the expert takes over for ``takeover_steps``."""
    config, stats = run.config, GateStats()
    gate = config.gate
    assert gate is not None
    while not run.done:
        for action in run.plan(actor):
            proposal = np.asarray(expert.act())
            reference = None if config.gate_reference is None else run.obs[config.gate_reference]
            decision = gate(scale(action), scale(proposal), reference)
            stats.add(decision)
            if decision.fire:
                _take_over(run, expert, proposal, config.takeover_steps)
                break  # control returns to the learner: re-plan from what it sees now
            run.step(action, label=False)
            if run.done:
                break
    return stats


def _take_over(run: _Recorder, expert: Expert, first: np.ndarray, steps: int) -> None:
    """The expert acts for ``steps`` steps, starting with the proposal the gate rejected the
    learner's action for (or fewer, if the episode ends first)."""
    run.step(first, label=True)
    for _ in range(steps - 1):
        if run.done:
            return
        run.step(expert.act(), label=True)


def run_rollout(
    env: gym.Env,
    seed: int,
    mode: Mode,
    config: RolloutConfig,
    actor: Actor | None = None,
    expert: Expert | None = None,
    on_step: Callable[[gym.Env], None] | None = None,
) -> RolloutEpisode:
    """One episode from ``env.reset(seed=seed)``; every step recorded (see module doc).

    ``on_step(env)`` is called after the reset and after every step (for videos).
    """
    if mode not in MODES:
        raise ValueError(f"run_rollout: mode must be one of {MODES}, got {mode!r}")
    if mode in ("expert", "gated") and expert is None:
        raise ValueError(f"run_rollout: mode {mode!r} needs an expert")
    if mode in ("gated", "learner") and actor is None:
        raise ValueError(f"run_rollout: mode {mode!r} needs an actor")
    if mode == "gated" and config.gate is None:
        raise ValueError("run_rollout: mode 'gated' needs config.gate")
    scale = ActionScale(env.action_space)
    run = _Recorder(env, seed, config, expert, on_step)
    stats = GateStats()
    if mode == "expert":
        _expert_drives(run, expert)  # type: ignore[arg-type]
    elif mode == "learner":
        _learner_drives(run, actor)  # type: ignore[arg-type]
    else:
        stats = _gated(run, actor, expert, scale)  # type: ignore[arg-type]
    return run.episode(seed, mode, stats.attrs())
