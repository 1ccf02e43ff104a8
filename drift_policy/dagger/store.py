"""What the DAgger loop needs from an episode store, and the episode it hands to one.

The loop reads demonstrations from an :class:`EpisodeSource` and appends its online rollouts
to an :class:`EpisodeStore`. ``drift_envs.data.EpisodeDataset`` satisfies both protocols
(its ``append`` takes any object with an episode's fields, such as :class:`RolloutEpisode`),
and any other store can be adapted in a few lines. Arrays are named as the dataset names
them: ``"actions"``, ``"is_expert_label"``, ``"rewards"``, ``"observations/<key>"`` and, where
the env's info reports them, ``"info/<key>"`` for the keys of :data:`RECORDED_INFO` (measured
for analysis: the training reads no ``info/`` array).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import numpy as np

#: The info keys a rollout records per step where the env reports them: how many pixels of
#: the object and of the target the camera image shows (the MVS environments' visibility).
RECORDED_INFO = ("object_pixels", "target_pixels")


@runtime_checkable
class EpisodeSource(Protocol):
    """Read access to recorded episodes."""

    def __len__(self) -> int: ...

    @property
    def lengths(self) -> np.ndarray: ...

    def read(
        self, episode: int, name: str, start: int = 0, stop: int | None = None
    ) -> np.ndarray: ...


@runtime_checkable
class EpisodeStore(EpisodeSource, Protocol):
    """An episode source the loop can append to, and cut back to a checkpoint's length.

    ``append`` must commit atomically (an episode is stored whole or not at all, even if the
    process dies during the call); ``truncate(n)`` keeps the first ``n`` episodes.
    """

    def append(self, episode: Any) -> int: ...

    def truncate(self, num_episodes: int) -> None: ...


@dataclasses.dataclass
class RolloutEpisode:
    """One online rollout, every step kept: step ``t`` pairs observation ``t`` with the
    action executed at ``t``, which is the expert's label where ``is_expert_label[t]``.

    The fields are those of ``drift_envs.data.Episode``, so an ``EpisodeDataset`` stores it
    as is. ``attrs`` carries the seed, the mode and the intervention counts; ``infos`` the
    values of :data:`RECORDED_INFO` that the env reported, step ``t``'s from the info that
    came with observation ``t``.
    """

    observations: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    is_expert_label: np.ndarray
    success: bool
    attrs: dict[str, Any] = dataclasses.field(default_factory=dict)
    infos: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def expert_labels(self) -> int:
        return int(np.count_nonzero(self.is_expert_label))


def read_episode(
    source: EpisodeSource, index: int, obs_names: dict[str, str]
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Observations (policy key -> array), actions and expert flags of one stored episode;
    ``obs_names`` maps the policy's observation keys to the stored names."""
    observations = {
        key: np.asarray(source.read(index, f"observations/{name}"))
        for key, name in obs_names.items()
    }
    actions = np.asarray(source.read(index, "actions"))
    labels = np.asarray(source.read(index, "is_expert_label"), dtype=bool)
    return observations, actions, labels
