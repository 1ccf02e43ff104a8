"""Scripted-expert episodes into a dataset: the collection loop behind demonstration datasets.

Episode k starts from ``reset(seed=first_seed + k)`` and the task's expert
(:func:`drift_envs.make_expert`) acts until the episode ends. With ``action_noise=s`` the
executed action is the expert's plus independent Gaussian noise of standard deviation ``s``
per step and dimension (normalised action units, clipped to [-1, 1]) while the expert's own
action is stored as the label, so the episodes visit states off the expert's path and show it
correcting. Every stored step has ``is_expert_label = True``. Failed episodes are discarded
unless ``keep_failed``; collection goes on with the next seed until enough are stored or the
attempts run out.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

if TYPE_CHECKING:
    import gymnasium as gym

    from drift_envs.data.dataset import EpisodeDataset


@dataclasses.dataclass(frozen=True)
class Collection:
    """What a collection did."""

    attempts: int
    successes: int
    stored: int
    stored_steps: int

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else 0.0


def collect_expert_episodes(
    env: gym.Env,
    dataset: EpisodeDataset,
    episodes: int,
    first_seed: int = 0,
    keep_failed: bool = False,
    max_attempts: int | None = None,
    action_noise: float = 0.0,
    video_path: Callable[[int], Path | None] | None = None,
    progress: bool = True,
    desc: str = "demonstrations",
) -> Collection:
    """The expert's episodes from ``reset(seed=first_seed + k)`` into ``dataset`` until it
    holds ``episodes`` more (failed ones only with ``keep_failed``) or ``max_attempts``
    (default ``2 * episodes + 10``) attempts were made. ``video_path(attempt)`` names an mp4
    for an attempt to film (None: not filmed); the env must render then."""
    from drift_envs.data.recorder import EpisodeRecorder
    from drift_envs.experts import make_expert
    from drift_envs.video import EpisodeVideo

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if action_noise < 0 or not np.isfinite(action_noise):
        raise ValueError(f"action_noise must be a finite number >= 0, got {action_noise}")
    if max_attempts is not None and max_attempts < 1:
        raise ValueError(f"max_attempts must be >= 1 or None, got {max_attempts}")
    expert, recorder = make_expert(env), EpisodeRecorder(env)
    noise = np.random.default_rng(first_seed)
    limit = 2 * episodes + 10 if max_attempts is None else max_attempts
    attempts = successes = stored = steps = 0
    with tqdm(total=episodes, desc=desc, unit="episode", disable=not progress) as bar:
        while stored < episodes and attempts < limit:
            seed = first_seed + attempts
            recorder.reset(seed=seed)
            expert.reset()
            path = video_path(attempts) if video_path is not None else None
            video = EpisodeVideo(path) if path is not None else None
            while not recorder.done:
                if video is not None and len(recorder) % 2 == 0:
                    video.capture(env)
                label = expert.act()
                action = label
                if action_noise:
                    action = label + noise.normal(0.0, action_noise, label.shape)
                    action = np.clip(action, -1.0, 1.0).astype(np.float32)
                recorder.step(action, label=label, is_expert_label=True)
            episode = recorder.episode(attrs={"seed": seed, "attempt": attempts})
            if video is not None:
                video.capture(env)
                video.close()
            attempts += 1
            successes += episode.success
            keep = episode.success or keep_failed
            if keep:
                dataset.append(episode)
                stored += 1
                steps += len(episode)
            # The postfix first, then the count, so that one refresh shows both up to date.
            bar.set_postfix(success_rate=f"{successes / attempts:.2f}", attempts=attempts,
                            refresh=False)  # fmt: skip
            if keep:
                bar.update(1)
            else:
                bar.refresh()
    return Collection(attempts, successes, stored, steps)
