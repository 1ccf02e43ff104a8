"""Evaluation of the learner alone on fixed seeds, batched through a Gymnasium vector env, on
one process or split across several.

Where the envs' info reports ``object_pixels`` (how many pixels of the object the camera
image shows, as the MVS environments do with pixel observations), the result also counts, per
episode, the steps the learner acted with the object in view: at least
:data:`IN_VIEW_PIXELS` pixels in the observation it acted on (the reset's, then each step's
until the episode ends).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np

from drift_policy.dagger.history import ObservationHistory, flatten_observation
from drift_policy.dagger.metrics import DurationStats, task_durations
from drift_policy.dagger.rollout import Actor
from drift_policy.dagger.world import World

#: The info key of the object's pixel count and the count from which the object is in view
#: (the value of ``drift_envs.visibility.IN_VIEW_PIXELS``; drift_policy does not import the
#: environments).
OBJECT_PIXELS = "object_pixels"
IN_VIEW_PIXELS = 20


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Success and duration (steps until the episode ended) of each evaluation episode, in
    seed order; a failed episode runs to the step cap, so its duration is the cap.

    Per episode too, from the envs' ``object_pixels`` (all zero, or empty, where the info has
    none): ``view_steps``, the steps whose observation had a count; ``in_view_steps``, those
    with the object in view; ``object_pixels``, the counts summed over them.
    """

    seeds: tuple[int, ...]
    successes: tuple[bool, ...]
    durations: tuple[int, ...]
    view_steps: tuple[int, ...] = ()
    in_view_steps: tuple[int, ...] = ()
    object_pixels: tuple[int, ...] = ()

    @classmethod
    def join(cls, parts: Sequence[EvalResult]) -> EvalResult:
        """The results of consecutive seed ranges as one, in the given order."""

        def joined(name: str) -> tuple[int, ...]:  # a part without counts counts zeros
            return tuple(v for p in parts for v in getattr(p, name) or (0,) * len(p.seeds))

        return cls(
            tuple(s for p in parts for s in p.seeds),
            tuple(s for p in parts for s in p.successes),
            tuple(d for p in parts for d in p.durations),
            joined("view_steps"),
            joined("in_view_steps"),
            joined("object_pixels"),
        )

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0

    @property
    def object_in_view(self) -> float | None:
        """The share of the learner's steps (over every episode, while it ran) with the
        object in view; None where the envs did not count its pixels."""
        steps = sum(self.view_steps)
        return sum(self.in_view_steps) / steps if steps else None

    @property
    def object_pixels_mean(self) -> float | None:
        """The object's mean pixel count over the same steps; None where not counted."""
        steps = sum(self.view_steps)
        return sum(self.object_pixels) / steps if steps else None

    @property
    def duration_all(self) -> DurationStats:
        """Task duration over every episode (failures counted at the step cap)."""
        return task_durations(self.durations, self.successes).all

    @property
    def duration_success(self) -> DurationStats:
        """Task duration over the successful episodes only."""
        return task_durations(self.durations, self.successes).success


def waves(seeds: Sequence[int], width: int) -> list[list[int]]:
    """``seeds`` in consecutive waves of ``width`` (the last may be shorter): what
    :func:`evaluate` resets the vector env with, one wave at a time."""
    if width < 1:
        raise ValueError(f"waves: width must be >= 1, got {width!r}")
    return [[int(s) for s in seeds[i : i + width]] for i in range(0, len(seeds), width)]


class _ObjectView:
    """Per sub-env: steps with an ``object_pixels`` count, steps in view, pixels summed."""

    def __init__(self, n: int) -> None:
        self.steps = np.zeros(n, dtype=np.int64)
        self.in_view = np.zeros(n, dtype=np.int64)
        self.pixels = np.zeros(n, dtype=np.int64)

    def add(self, info: Mapping[str, np.ndarray], counted: np.ndarray) -> None:
        """Count the observations that come with ``info`` for the sub-envs ``counted`` whose
        info has a count (the vector env's ``_object_pixels`` mask)."""
        if OBJECT_PIXELS not in info:
            return
        pixels = np.asarray(info[OBJECT_PIXELS], dtype=np.int64)
        mask = counted & np.asarray(info.get(f"_{OBJECT_PIXELS}", True), dtype=bool)
        self.steps[mask] += 1
        self.in_view[mask] += pixels[mask] >= IN_VIEW_PIXELS
        self.pixels[mask] += pixels[mask]


def _wave(
    envs: gym.vector.VectorEnv,
    actor: Actor,
    wave: list[int],
    obs_names: Mapping[str, str],
    obs_horizon: int,
) -> EvalResult:
    """One reset of the vector env with a seed per sub-env, stepped until each of the first
    ``len(wave)`` sub-envs has ended once. Spare sub-envs (a last wave that does not fill the
    vector env) repeat the last seed and are ignored."""
    n = envs.num_envs
    obs, info = envs.reset(seed=wave + [wave[-1]] * (n - len(wave)))
    history = ObservationHistory(obs_horizon)
    history.reset(flatten_observation(obs))
    done = np.zeros(n, dtype=bool)
    done[len(wave) :] = True
    success = np.zeros(n, dtype=bool)
    length = np.zeros(n, dtype=np.int64)
    view = _ObjectView(n)
    view.add(info, ~done)  # the first observation of every episode
    while not done.all():
        chunk = np.asarray(actor(history.batch(obs_names)))
        for j in range(chunk.shape[1]):
            obs, _, terminated, truncated, info = envs.step(chunk[:, j].astype(np.float32))
            history.push(flatten_observation(obs))
            running = ~done
            length[running] += 1
            ended = running & (np.asarray(terminated) | np.asarray(truncated))
            if ended.any():
                flags = np.asarray(info.get("is_success", np.zeros(n, dtype=bool)))
                success[ended] = flags[ended].astype(bool)
                done |= ended
            view.add(info, ~done)  # the observations the running episodes act on next
            if done.all():
                break
    k = len(wave)
    return EvalResult(
        tuple(wave),
        tuple(bool(s) for s in success[:k]),
        tuple(int(d) for d in length[:k]),
        tuple(int(v) for v in view.steps[:k]),
        tuple(int(v) for v in view.in_view[:k]),
        tuple(int(v) for v in view.pixels[:k]),
    )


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
    (what a sub-env does after its end is ignored, its ``object_pixels`` too).
    """
    parts = [
        _wave(envs, actor, wave, obs_names, obs_horizon) for wave in waves(seeds, envs.num_envs)
    ]
    return EvalResult.join(parts)


def evaluate_waves(
    envs: gym.vector.VectorEnv | None,
    actor_for: Callable[[int], Actor],
    seeds: Sequence[int],
    obs_names: Mapping[str, str],
    obs_horizon: int,
    width: int,
    world: World | None = None,
) -> EvalResult:
    """:func:`evaluate` one wave of ``width`` seeds at a time, each wave with its own actor
    ``actor_for(first seed of the wave)`` (an actor whose sampling noise is seeded by that
    seed), so that an episode's outcome depends on its wave alone, not on the waves before.

    Under several processes (``world``) process k runs waves k, k + N, ... and the outcomes
    are gathered on every process, in seed order: the same result as one process computes on
    the same seeds. ``envs`` (``width`` sub-envs) may be None on a process that runs no
    wave.
    """
    world = World.single() if world is None else world
    all_waves = waves(seeds, width)
    mine = {}
    for index in range(world.rank, len(all_waves), world.size):
        if envs is None or envs.num_envs != width:
            raise ValueError(f"evaluate_waves: need a vector env of {width} sub-envs, got {envs}")
        wave = all_waves[index]
        mine[index] = evaluate(envs, actor_for(wave[0]), wave, obs_names, obs_horizon)
    parts = {i: part for gathered in world.gather(mine) for i, part in gathered.items()}
    return EvalResult.join([parts[i] for i in range(len(all_waves))])
