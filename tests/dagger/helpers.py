"""Helpers for the DAgger tests: a scripted expert whose next action the learner can read
before the gate compares the two."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import drift_envs


class PeekingExpert:
    """The scripted expert, with ``peek()``: the action ``act()`` will return for the
    current state, computed once (so a learner can propose exactly the expert's action)."""

    def __init__(self, env: gym.Env) -> None:
        self.inner = drift_envs.make_expert(env)
        self._next: np.ndarray | None = None
        self.acts = 0

    def reset(self) -> None:
        self.inner.reset()
        self._next = None

    def peek(self) -> np.ndarray:
        if self._next is None:
            self._next = np.asarray(self.inner.act(), dtype=np.float32).copy()
        return self._next

    def act(self) -> np.ndarray:
        action = self.peek()
        self._next = None
        self.acts += 1
        return action
