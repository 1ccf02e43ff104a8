"""Demonstration datasets: episodes stored with zarr, appended atomically, read lazily.

Needs the ``data`` extra (zarr 3). See :mod:`drift_envs.data.dataset` for the format.
"""

from drift_envs.data.collect import Collection, collect_expert_episodes
from drift_envs.data.dataset import EpisodeDataset, EpisodeReader
from drift_envs.data.episode import Episode, flatten_observation
from drift_envs.data.recorder import EpisodeRecorder

__all__ = [
    "Collection",
    "Episode",
    "EpisodeDataset",
    "EpisodeReader",
    "EpisodeRecorder",
    "collect_expert_episodes",
    "flatten_observation",
]
