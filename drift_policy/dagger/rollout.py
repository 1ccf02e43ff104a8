"""Rollouts for DAgger: the expert alone, the learner gated by the expert, the learner alone,
and batched evaluation on fixed seeds through a Gymnasium vector env.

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
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal, Protocol

import gymnasium as gym
import numpy as np

from drift_policy.dagger.gate import ExpertGate
from drift_policy.dagger.store import RolloutEpisode

Mode = Literal["expert", "gated", "learner"]
MODES = ("expert", "gated", "learner")
Actor = Callable[[dict[str, np.ndarray]], np.ndarray]


class Expert(Protocol):
    def reset(self) -> None: ...

    def act(self) -> np.ndarray: ...


def flatten_observation(obs: Mapping[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    """Nested observation dicts to flat ``"a/b"`` keys (the names episode stores use)."""
    flat: dict[str, np.ndarray] = {}
    for key, value in obs.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten_observation(value, prefix=name + "/"))
        else:
            flat[name] = np.asarray(value)
    return flat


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
class History:
    """The last ``horizon`` observations of each key (the first one repeated at the start)."""

    horizon: int
    frames: dict[str, list[np.ndarray]] = dataclasses.field(default_factory=dict)

    def reset(self, obs: Mapping[str, np.ndarray]) -> None:
        self.frames = {k: [np.asarray(v)] * self.horizon for k, v in obs.items()}

    def push(self, obs: Mapping[str, np.ndarray]) -> None:
        for k, v in obs.items():
            self.frames[k] = [*self.frames[k][1:], np.asarray(v)]

    def batch(self, names: Mapping[str, str]) -> dict[str, np.ndarray]:
        """``{policy key: (1, horizon, ...)}`` for the stored names in ``names``."""
        return {key: np.stack(self.frames[name])[None] for key, name in names.items()}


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
    obs, info = env.reset(seed=seed)
    if expert is not None:
        expert.reset()
    flat = flatten_observation(obs)
    history = History(config.obs_horizon)
    history.reset(flat)
    if on_step is not None:
        on_step(env)
    steps: list[tuple[dict[str, np.ndarray], np.ndarray, float, bool]] = []
    chunk: list[np.ndarray] = []
    takeover_left = 0
    interventions = gate_checks = by_cosine = by_distance = 0
    cosines: list[float] = []
    distances: list[float] = []
    terminated = truncated = False
    limit = config.max_steps
    while not (terminated or truncated) and (limit is None or len(steps) < limit):
        label = False
        if mode == "expert":
            action, label = np.asarray(expert.act()), True  # type: ignore[union-attr]
        elif takeover_left > 0:
            action, label = np.asarray(expert.act()), True  # type: ignore[union-attr]
            takeover_left -= 1
        else:
            if not chunk:
                planned = np.asarray(actor(history.batch(config.obs_names)))  # type: ignore[misc]
                chunk = list(planned[0])
            action = chunk.pop(0)
            if mode == "gated":
                proposal = np.asarray(expert.act())  # type: ignore[union-attr]
                reference = None if config.gate_reference is None else flat[config.gate_reference]
                decision = config.gate(  # type: ignore[misc]
                    scale(action), scale(proposal), None if reference is None else reference
                )
                gate_checks += 1
                cosines.append(decision.cosine)
                distances.append(decision.distance)
                if decision.fire:
                    interventions += 1
                    by_cosine += decision.by_cosine
                    by_distance += decision.by_distance
                    action, label = proposal, True
                    takeover_left = config.takeover_steps - 1
                    chunk = []
        if takeover_left == 0 and label and mode == "gated":
            chunk = []  # control returns to the learner: re-plan from what it sees now
        action = np.asarray(action, dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        steps.append((flat, action, float(reward), bool(label)))
        flat = flatten_observation(obs)
        history.push(flat)
        if on_step is not None:
            on_step(env)
    keys = steps[0][0].keys()
    return RolloutEpisode(
        observations={k: np.stack([s[0][k] for s in steps]) for k in keys},
        actions=np.stack([s[1] for s in steps]),
        rewards=np.array([s[2] for s in steps], dtype=np.float64),
        is_expert_label=np.array([s[3] for s in steps], dtype=bool),
        success=bool(info.get("is_success", False)),
        attrs={
            "seed": int(seed),
            "mode": mode,
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            "interventions": interventions,
            "gate_checks": gate_checks,
            "fired_by_cosine": by_cosine,
            "fired_by_distance": by_distance,
            "cosine_min": float(min(cosines)) if cosines else None,
            "cosine_mean": float(np.mean(cosines)) if cosines else None,
            "distance_mean": float(np.mean(distances)) if distances else None,
        },
    )


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Success and duration of each evaluation episode, in seed order."""

    seeds: tuple[int, ...]
    successes: tuple[bool, ...]
    durations: tuple[int, ...]

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0

    @property
    def duration_mean(self) -> float:
        return float(np.mean(self.durations)) if self.durations else 0.0

    @property
    def duration_std(self) -> float:
        return float(np.std(self.durations)) if self.durations else 0.0


def evaluate(
    envs: gym.vector.VectorEnv,
    actor: Actor,
    seeds: Sequence[int],
    obs_names: Mapping[str, str],
    obs_horizon: int,
) -> EvalResult:
    """The learner alone on every seed of ``seeds``, ``envs.num_envs`` episodes at a time.

    Each wave resets the vector env with one seed per sub-env, plans all running episodes'
    chunks in one batched call to ``actor`` and steps until every sub-env has ended once
    (what a sub-env does after its end is ignored). Episode durations are steps until the end.
    """
    n = envs.num_envs
    successes: list[bool] = []
    durations: list[int] = []
    for start in range(0, len(seeds), n):
        wave = [int(s) for s in seeds[start : start + n]]
        wave_seeds = wave + [wave[-1]] * (n - len(wave))  # spare sub-envs repeat a seed
        obs, _ = envs.reset(seed=wave_seeds)
        flat = flatten_observation(obs)
        frames = {k: [v] * obs_horizon for k, v in flat.items()}
        done = np.zeros(n, dtype=bool)
        done[len(wave) :] = True
        success = np.zeros(n, dtype=bool)
        length = np.zeros(n, dtype=np.int64)
        while not done.all():
            batch = {key: np.stack(frames[name], axis=1) for key, name in obs_names.items()}
            chunk = np.asarray(actor(batch))
            for j in range(chunk.shape[1]):
                obs, _, terminated, truncated, info = envs.step(chunk[:, j].astype(np.float32))
                flat = flatten_observation(obs)
                for k, v in flat.items():
                    frames[k] = [*frames[k][1:], v]
                running = ~done
                length[running] += 1
                ended = running & (np.asarray(terminated) | np.asarray(truncated))
                if ended.any():
                    flags = np.asarray(info.get("is_success", np.zeros(n, dtype=bool)))
                    success[ended] = flags[ended].astype(bool)
                    done |= ended
                if done.all():
                    break
        successes += success[: len(wave)].tolist()
        durations += length[: len(wave)].tolist()
    return EvalResult(tuple(int(s) for s in seeds), tuple(successes), tuple(durations))
