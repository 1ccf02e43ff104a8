"""Flat observation names and the observation history a policy plans from.

Rollouts (one env) and evaluations (a vector env) both keep an :class:`ObservationHistory`:
the last ``horizon`` observations of every key, for a batch of episodes, with the first
observation repeated before the start, as the training windows pad an episode's beginning.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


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


class ObservationHistory:
    """The last ``horizon`` batched observations ``{flat name: (B, ...)}`` of each key."""

    def __init__(self, horizon: int) -> None:
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"ObservationHistory: horizon must be an int >= 1, got {horizon!r}")
        self.horizon = horizon
        self.frames: dict[str, list[np.ndarray]] = {}

    def reset(self, obs: Mapping[str, np.ndarray]) -> None:
        """Start again from ``obs``, repeated ``horizon`` times."""
        self.frames = {k: [np.asarray(v)] * self.horizon for k, v in obs.items()}

    def push(self, obs: Mapping[str, np.ndarray]) -> None:
        """Append the newest observation, dropping the oldest."""
        for k, v in obs.items():
            self.frames[k] = [*self.frames[k][1:], np.asarray(v)]

    def batch(self, names: Mapping[str, str]) -> dict[str, np.ndarray]:
        """``{policy key: (B, horizon, ...)}`` for the flat names in ``names``
        (policy key -> flat name), what an actor takes."""
        return {key: np.stack(self.frames[name], axis=1) for key, name in names.items()}


def batch_of_one(obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One env's observation as a batch of one (a leading axis of size 1)."""
    return {k: np.asarray(v)[None] for k, v in obs.items()}
