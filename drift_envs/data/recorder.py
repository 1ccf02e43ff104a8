"""Record an episode while stepping an MVS environment."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from drift_envs.data.episode import Episode, flatten_observation
from drift_envs.errors import InvalidArgumentError
from drift_envs.visibility import VISIBILITY_KEYS


class EpisodeRecorder:
    """Steps ``env`` and keeps what a dataset stores: observation ``t``, the action labelled
    for it, the reward that followed and whether the label is the expert's.

    Besides the env's own observation it records ``agent_pos`` and ``environment_state`` of
    every step (read from the simulator when ``obs_type`` leaves them out), so pixel and
    state policies can learn from the same data, and the visibility counts of the info
    (``object_pixels``, ``target_pixels``) where the env reports them, as
    :attr:`Episode.infos`: step ``t``'s are those of the info that came with observation
    ``t`` (the reset's for ``t = 0``, step ``t - 1``'s after)::

        recorder = EpisodeRecorder(env)
        obs, info = recorder.reset(seed=0)
        while not recorder.done:
            recorder.step(expert.act())
        dataset.append(recorder.episode(attrs={"seed": 0}))
    """

    def __init__(self, env: gym.Env):
        from drift_envs.mvs_env import MVSEnv

        if not isinstance(env.unwrapped, MVSEnv):
            raise InvalidArgumentError(
                f"EpisodeRecorder needs a drift_envs MVS environment, got "
                f"{type(env.unwrapped).__name__}"
            )
        self.env = env
        self._steps: list[tuple[dict[str, np.ndarray], np.ndarray, float, bool, dict]] = []
        self._obs: dict[str, np.ndarray] | None = None
        self._seen: dict[str, float] = {}  # the recorded info values of self._obs
        self.terminated = self.truncated = False
        self.info: dict[str, Any] = {}

    @property
    def done(self) -> bool:
        """The episode has ended (terminated or truncated)."""
        return self.terminated or self.truncated

    def __len__(self) -> int:
        return len(self._steps)

    def reset(self, **kwargs: Any) -> tuple[dict, dict]:
        """``env.reset(**kwargs)``, starting a new recording."""
        obs, info = self.env.reset(**kwargs)
        self._steps = []
        self._obs = self._record_observation(obs)
        self._seen = _recorded_info(info)
        self.terminated = self.truncated = False
        self.info = info
        return obs, info

    def step(
        self, action: np.ndarray, *, label: np.ndarray | None = None, is_expert_label: bool = True
    ) -> tuple[dict, float, bool, bool, dict]:
        """``env.step(action)``, recording the step.

        ``label`` is the action stored for this step (default: ``action``); pass the
        expert's action when a noisy or a learner's action was executed but the expert's is
        the label. ``is_expert_label`` says whether the stored action is an expert label.
        """
        if self._obs is None:
            raise InvalidArgumentError("call reset() before step()")
        if self.done:
            raise InvalidArgumentError("the episode has ended; call reset()")
        stored = np.array(action if label is None else label, dtype=np.float32)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps.append((self._obs, stored, float(reward), bool(is_expert_label), self._seen))
        self._obs = self._record_observation(obs)
        self._seen = _recorded_info(info)
        self.terminated, self.truncated, self.info = bool(terminated), bool(truncated), info
        return obs, reward, terminated, truncated, info

    def episode(self, attrs: dict[str, Any] | None = None) -> Episode:
        """The steps so far as an :class:`Episode` (success from the last ``info``)."""
        if not self._steps:
            raise InvalidArgumentError("no steps recorded")
        keys = self._steps[0][0].keys()
        return Episode(
            observations={k: np.stack([s[0][k] for s in self._steps]) for k in keys},
            actions=np.stack([s[1] for s in self._steps]),
            rewards=np.array([s[2] for s in self._steps], dtype=np.float64),
            is_expert_label=np.array([s[3] for s in self._steps], dtype=bool),
            success=bool(self.info.get("is_success", False)),
            attrs={
                "terminated": self.terminated,
                "truncated": self.truncated,
                **(attrs or {}),
            },
            infos={k: np.array([s[4][k] for s in self._steps]) for k in self._steps[0][4]},
        )

    def _record_observation(self, obs: dict) -> dict[str, np.ndarray]:
        flat = flatten_observation(obs)
        for key, value in self.env.unwrapped.state_observation().items():
            flat.setdefault(key, value)
        return flat


def _recorded_info(info: dict[str, Any]) -> dict[str, float]:
    """The values of ``info`` that an episode records per step: the visibility counts."""
    return {key: info[key] for key in VISIBILITY_KEYS if key in info}
