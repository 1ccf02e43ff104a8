"""Episode videos: the ``overview`` camera and the arm camera's ``viewpoint`` side by side."""

from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np

from drift_envs.errors import InvalidArgumentError


def side_by_side(overview: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """The overview frame with the viewpoint image scaled up (whole pixels) on its right."""
    scale = max(1, overview.shape[0] // viewpoint.shape[0])
    big = viewpoint.repeat(scale, axis=0).repeat(scale, axis=1)
    canvas = np.zeros(
        (max(overview.shape[0], big.shape[0]), overview.shape[1] + big.shape[1], 3), np.uint8
    )
    canvas[: overview.shape[0], : overview.shape[1]] = overview
    canvas[: big.shape[0], overview.shape[1] :] = big
    return canvas


class EpisodeVideo:
    """An mp4 (imageio + ffmpeg, H.264) of episodes, one side-by-side frame per capture.

    ``env`` must have ``render_mode="rgb_array"``: :meth:`capture` takes ``env.render()``
    (the overview) and the viewpoint image the policy sees. Frame sizes must stay the same
    within a file; odd sizes are padded (H.264 wants even ones)::

        with EpisodeVideo("runs/episode.mp4", fps=25) as video:
            video.capture(env)          # after reset and after every second step, say
    """

    def __init__(self, path: str | os.PathLike[str], fps: float = 25.0):
        if not fps > 0:
            raise InvalidArgumentError(f"fps must be positive, got {fps!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.frames = 0
        self._writer = imageio.get_writer(self.path, fps=fps, macro_block_size=2)

    def add(self, overview: np.ndarray, viewpoint: np.ndarray) -> None:
        """Append one frame made of the two images."""
        self._writer.append_data(side_by_side(overview, viewpoint))
        self.frames += 1

    def capture(self, env: gym.Env) -> None:
        """Append the env's current overview and viewpoint images."""
        overview = env.render()
        if overview is None:
            raise InvalidArgumentError("EpisodeVideo needs an env with render_mode='rgb_array'")
        self.add(overview, env.unwrapped.render_viewpoint())

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> EpisodeVideo:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
