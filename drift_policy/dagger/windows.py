"""Training windows over recorded episodes, with expert-labelled targets only.

A window for step ``t`` of an episode holds the observations of steps ``t - To + 1 .. t``
(``To`` = obs_horizon) and the target actions of steps ``t - To + 1 .. t - To + Tp``
(``Tp`` = pred_horizon), as in Chi et al.'s diffusion policy. At the two ends of an episode
the indices are clamped (the first observation and action repeated before the start, the last
ones after the end, at most ``Ta - 1`` steps past it: ``Ta`` = action_horizon), which is Chi
et al.'s padding.

**Only expert labels are targets.** A window is used only if every one of its target steps
(after clamping) is expert-labelled. Observation steps may have been driven by the learner:
an observation is what the robot saw, whoever acted. Within an episode no window crosses from
an expert-labelled segment into a learner-driven step; padding only repeats an episode's own
first or last label, and only when that label is the expert's. So a correction of fewer than
``Tp`` steps in the middle of an episode yields no window (its labels are still counted and
kept on disk); the DAgger loop therefore keeps the expert in control for a minimum number of
steps after the gate fires.

All arrays live in memory (low-dimensional observations: a few MB for thousands of steps);
batches are gathered with vectorised indexing.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def valid_window_starts(
    is_expert_label: np.ndarray, obs_horizon: int, pred_horizon: int, action_horizon: int
) -> np.ndarray:
    """Start steps ``s`` (first target step, possibly negative) of the valid windows of one
    episode: every clamped target step in ``s .. s + pred_horizon - 1`` is expert-labelled."""
    labels = np.asarray(is_expert_label, dtype=bool)
    length = labels.shape[0]
    if length == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.arange(-(obs_horizon - 1), length - pred_horizon + action_horizon, dtype=np.int64)
    if starts.size == 0:
        return starts
    lo = np.clip(starts, 0, length - 1)
    hi = np.clip(starts + pred_horizon - 1, 0, length - 1)
    # Non-expert steps in [lo, hi] from a prefix sum.
    bad = np.concatenate([[0], np.cumsum(~labels)])
    return starts[(bad[hi + 1] - bad[lo]) == 0]


class WindowSampler:
    """Holds episodes and samples training batches of valid windows.

    ``add_episode(observations, actions, is_expert_label)`` with ``observations`` a dict of
    ``(T, ...)`` arrays (the keys the policy reads). ``sample(batch_size, rng)`` returns
    ``{"obs": {key: (B, To, ...)}, "action": (B, Tp, A)}`` as numpy arrays, windows drawn
    uniformly (with replacement) from all valid windows of all episodes.
    """

    def __init__(self, obs_horizon: int, pred_horizon: int, action_horizon: int) -> None:
        for name, value in (
            ("obs_horizon", obs_horizon),
            ("pred_horizon", pred_horizon),
            ("action_horizon", action_horizon),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"WindowSampler: {name} must be a positive int, got {value!r}")
        if obs_horizon - 1 + action_horizon > pred_horizon:
            raise ValueError(
                "WindowSampler: obs_horizon - 1 + action_horizon must not exceed pred_horizon"
            )
        self.obs_horizon = obs_horizon
        self.pred_horizon = pred_horizon
        self.action_horizon = action_horizon
        self._obs: dict[str, list[np.ndarray]] = {}
        self._actions: list[np.ndarray] = []
        self._labels: list[np.ndarray] = []
        self._window_parts: list[np.ndarray] = []  # (n, 3): start, episode lo, episode hi
        self._offset = 0
        self._flat: tuple[dict[str, np.ndarray], np.ndarray, np.ndarray] | None = None

    # -- filling ------------------------------------------------------------------------

    def add_episode(
        self,
        observations: Mapping[str, np.ndarray],
        actions: np.ndarray,
        is_expert_label: np.ndarray,
    ) -> int:
        """Add one episode; returns the number of valid windows it brings."""
        actions = np.asarray(actions, dtype=np.float32)
        labels = np.asarray(is_expert_label, dtype=bool)
        length = actions.shape[0]
        if actions.ndim != 2 or labels.shape != (length,) or length == 0:
            raise ValueError(
                f"WindowSampler.add_episode: actions must be (T, A) with T >= 1 and labels "
                f"(T,); got {actions.shape} and {labels.shape}"
            )
        if not np.isfinite(actions[labels]).all():
            raise ValueError("WindowSampler.add_episode: expert-labelled actions hold NaN/inf")
        if self._actions and actions.shape[1] != self._actions[0].shape[1]:
            raise ValueError(
                f"WindowSampler.add_episode: action dim {actions.shape[1]} differs from "
                f"{self._actions[0].shape[1]}"
            )
        keys = set(observations)
        if self._actions and keys != set(self._obs):
            raise ValueError(
                f"WindowSampler.add_episode: observation keys {sorted(keys)} differ from "
                f"{sorted(self._obs)}"
            )
        for key, value in observations.items():
            value = np.asarray(value)
            if value.shape[0] != length:
                raise ValueError(
                    f"WindowSampler.add_episode: observation {key!r} has {value.shape[0]} steps,"
                    f" actions {length}"
                )
            self._obs.setdefault(key, []).append(value)
        self._actions.append(actions)
        self._labels.append(labels)
        starts = valid_window_starts(
            labels, self.obs_horizon, self.pred_horizon, self.action_horizon
        )
        lo, hi = self._offset, self._offset + length - 1
        part = np.stack(
            [starts + lo, np.full_like(starts, lo), np.full_like(starts, hi)], axis=1
        ).reshape(-1, 3)
        self._window_parts.append(part)
        self._offset += length
        self._flat = None
        return int(starts.size)

    # -- reading ------------------------------------------------------------------------

    @property
    def num_episodes(self) -> int:
        return len(self._actions)

    @property
    def num_steps(self) -> int:
        return self._offset

    @property
    def num_expert_labels(self) -> int:
        return int(sum(int(labels.sum()) for labels in self._labels))

    def __len__(self) -> int:
        """Number of valid windows."""
        return int(sum(part.shape[0] for part in self._window_parts))

    def windows(self) -> np.ndarray:
        """``(n, 3)`` int64: per valid window its first target step, and the first and last
        step of its episode, as indices into the concatenated steps."""
        if not self._window_parts:
            return np.zeros((0, 3), dtype=np.int64)
        return np.concatenate(self._window_parts)

    def _arrays(self) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        if self._flat is None:
            obs = {k: np.concatenate(v) for k, v in self._obs.items()}
            self._flat = (obs, np.concatenate(self._actions), self.windows())
        return self._flat

    def gather(self, window_ids: np.ndarray) -> dict[str, object]:
        """The windows ``window_ids`` (rows of :meth:`windows`) as a numpy batch."""
        obs, actions, windows = self._arrays()
        rows = windows[np.asarray(window_ids, dtype=np.int64)]
        start, lo, hi = rows[:, :1], rows[:, 1:2], rows[:, 2:3]
        obs_steps = np.clip(start + np.arange(self.obs_horizon), lo, hi)
        act_steps = np.clip(start + np.arange(self.pred_horizon), lo, hi)
        return {
            "obs": {k: v[obs_steps] for k, v in obs.items()},
            "action": actions[act_steps],
            "target_steps": act_steps,
        }

    def target_labels(self, target_steps: np.ndarray) -> np.ndarray:
        """Whether each target step is expert-labelled (for checks and tests)."""
        return np.concatenate(self._labels)[target_steps]

    def sample(
        self, batch_size: int, rng: np.random.Generator, shard: slice | None = None
    ) -> dict[str, object]:
        """``batch_size`` windows drawn uniformly with replacement; with ``shard``, only
        those rows of the drawn batch are gathered (a process's part of a global batch: every
        process draws the same windows from equal generators and takes its own rows)."""
        count = len(self)
        if count == 0:
            raise ValueError("WindowSampler.sample: no valid window (no expert-labelled data)")
        ids = rng.integers(0, count, size=batch_size)
        return self.gather(ids if shard is None else ids[shard])

    def steps_of(self, key: str) -> np.ndarray:
        """Every step's ``key`` observation, concatenated (for fitting a normaliser)."""
        return self._arrays()[0][key]
