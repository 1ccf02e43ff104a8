"""One recorded episode in memory, checked before it is written anywhere."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drift_envs.errors import InvalidArgumentError

#: The per-step arrays besides the observations, and the dtype each is stored with.
STEP_ARRAYS = {"actions": np.float32, "rewards": np.float64, "is_expert_label": np.bool_}
#: Where the per-step values of the env's info are stored: ``info/<key>``.
INFO_PREFIX = "info/"


@dataclass
class Episode:
    """The steps of one episode: step ``t`` pairs observation ``t`` with action ``t``.

    Attributes:
        observations: flat keys (``"agent_pos"``, ``"environment_state"``,
            ``"pixels/viewpoint"``) to arrays of shape ``(T, ...)``; images as uint8.
        actions: ``(T, action_dim)`` float32, the action labelled for each observation.
        rewards: ``(T,)`` float64, the reward that followed each step.
        is_expert_label: ``(T,)`` bool, whether ``actions[t]`` is the expert's.
        success: whether the episode reached its goal.
        attrs: JSON-serialisable facts about the episode (seed, source, ...).
        infos: numeric values of the env's info, one ``(T,)`` array per key, each value the
            one that describes observation ``t`` (``object_pixels``, ``target_pixels``:
            what the arm camera's image ``t`` shows); empty when none were recorded.
    """

    observations: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    is_expert_label: np.ndarray
    success: bool
    attrs: dict[str, Any] = field(default_factory=dict)
    infos: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(np.shape(self.actions)[0])

    def arrays(self) -> dict[str, np.ndarray]:
        """Every per-step array under its storage name (``observations/...``, ``info/...``
        and the rest)."""
        out = {f"observations/{key}": value for key, value in self.observations.items()}
        out.update(actions=self.actions, rewards=self.rewards, is_expert_label=self.is_expert_label)
        out.update({f"{INFO_PREFIX}{key}": value for key, value in self.infos.items()})
        return out

    def validated(self) -> Episode:
        """This episode with its arrays in their stored dtypes; a clear error if malformed."""
        if not self.observations:
            raise InvalidArgumentError("episode has no observations")
        for key in self.infos:
            if not isinstance(key, str) or not key or "/" in key:
                raise InvalidArgumentError(
                    f"episode infos keys must be non-empty names without '/', got {key!r}"
                )
        steps = len(self)
        if steps < 1:
            raise InvalidArgumentError("episode has no steps (actions has length 0)")
        arrays: dict[str, np.ndarray] = {}
        for name, value in self.arrays().items():
            arr = np.asarray(value)
            if arr.ndim < 1 or arr.shape[0] != steps:
                raise InvalidArgumentError(
                    f"episode array {name!r} must have {steps} steps along its first axis, "
                    f"got shape {arr.shape}"
                )
            want = STEP_ARRAYS.get(name)
            if want is np.bool_ and arr.dtype != np.bool_:
                raise InvalidArgumentError(f"{name!r} must be bool, got dtype {arr.dtype}")
            if want is not None:
                arr = arr.astype(want, copy=False)
            if arr.dtype.kind not in "biuf":
                raise InvalidArgumentError(f"{name!r} must be numeric, got dtype {arr.dtype}")
            if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                raise InvalidArgumentError(f"episode array {name!r} has non-finite entries")
            arrays[name] = np.ascontiguousarray(arr)
        if arrays["actions"].ndim != 2:
            raise InvalidArgumentError(
                f"actions must have shape (T, action_dim), got {arrays['actions'].shape}"
            )
        infos = [f"{INFO_PREFIX}{key}" for key in self.infos]
        for name in ("rewards", "is_expert_label", *infos):
            if arrays[name].ndim != 1:
                shape = arrays[name].shape
                raise InvalidArgumentError(f"{name!r} must have shape (T,), got {shape}")
        try:
            json.dumps(self.attrs)
        except TypeError as exc:
            raise InvalidArgumentError(f"episode attrs must be JSON-serialisable: {exc}") from exc
        return Episode(
            observations={key: arrays[f"observations/{key}"] for key in sorted(self.observations)},
            actions=arrays["actions"],
            rewards=arrays["rewards"],
            is_expert_label=arrays["is_expert_label"],
            success=bool(self.success),
            attrs=dict(self.attrs),
            infos={key: arrays[f"{INFO_PREFIX}{key}"] for key in sorted(self.infos)},
        )


def flatten_observation(obs: dict[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    """``{"pixels": {"viewpoint": a}, "agent_pos": b}`` -> ``{"pixels/viewpoint": a, ...}``."""
    flat: dict[str, np.ndarray] = {}
    for key, value in obs.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten_observation(value, prefix=name + "/"))
        else:
            flat[name] = np.asarray(value)
    return flat
