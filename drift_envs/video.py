"""Episode videos: the ``overview`` camera and the arm camera's ``viewpoint`` side by side,
each labelled."""

from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from drift_envs import scene
from drift_envs.errors import InvalidArgumentError
from drift_envs.mvs_env import MVSEnv

LABELS = ("overview", "arm camera")
OVERVIEW_SIZE = (480, 360)  # width, height: the cube is about 20 px across (436 px of it)
LABEL_FOREGROUND = (240, 240, 240)
LABEL_BACKGROUND = (24, 24, 28)
LABEL_OPACITY = 0.75  # of the label's box over the picture


def _font(height: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    """Pillow's built-in font (no file needed), sized for a label ``height`` px high."""
    try:
        return ImageFont.load_default(size=max(8, round(0.7 * height)))
    except (TypeError, OSError):  # Pillow < 10.1 or without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def draw_label(image: np.ndarray, text: str, x: int, height: int) -> None:
    """Write ``text`` in place into the top-left corner of ``image`` at column ``x``: light
    letters on a dark box ``height`` px high, blended over the picture."""
    font = _font(height)
    box_width = round(font.getlength(text)) + 8
    box_width = min(box_width, image.shape[1] - x)
    label = Image.new("RGB", (box_width, height), LABEL_BACKGROUND)
    draw = ImageDraw.Draw(label)
    top, bottom = draw.textbbox((0, 0), text, font=font)[1::2]
    draw.text((4, (height - (bottom + top)) // 2), text, fill=LABEL_FOREGROUND, font=font)
    region = image[:height, x : x + box_width].astype(np.float32)
    blended = LABEL_OPACITY * np.asarray(label, np.float32) + (1 - LABEL_OPACITY) * region
    image[:height, x : x + box_width] = np.round(blended).astype(np.uint8)


def side_by_side(
    overview: np.ndarray,
    viewpoint: np.ndarray,
    labels: tuple[str, str] | None = None,
) -> np.ndarray:
    """The overview frame with the viewpoint image scaled up (whole pixels) on its right;
    with ``labels``, each view's name in its top-left corner."""
    scale = max(1, overview.shape[0] // viewpoint.shape[0])
    big = viewpoint.repeat(scale, axis=0).repeat(scale, axis=1)
    canvas = np.zeros(
        (max(overview.shape[0], big.shape[0]), overview.shape[1] + big.shape[1], 3), np.uint8
    )
    canvas[: overview.shape[0], : overview.shape[1]] = overview
    canvas[: big.shape[0], overview.shape[1] :] = big
    if labels is not None:
        height = min(max(12, canvas.shape[0] // 16), canvas.shape[0])
        draw_label(canvas, labels[0], 0, height)
        draw_label(canvas, labels[1], overview.shape[1], height)
    return canvas


class EpisodeVideo:
    """An mp4 (imageio + ffmpeg, H.264) of episodes, one side-by-side frame per capture.

    :meth:`capture` renders the env's ``overview`` camera at ``overview_size`` (default 480 x
    360, whatever the env's ``render_width`` and ``render_mode``; ``None``: take
    ``env.render()``, which needs ``render_mode="rgb_array"``) and the viewpoint image the
    policy sees, scaled up beside it, each labelled in its top-left corner ("overview", "arm
    camera"; ``labels=None``: no labels). Frame sizes must stay the same within a file; odd
    sizes are padded (H.264 wants even ones)::

        with EpisodeVideo("runs/episode.mp4", fps=25) as video:
            video.capture(env)          # after reset and after every second step, say
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        fps: float = 25.0,
        *,
        overview_size: tuple[int, int] | None = OVERVIEW_SIZE,
        labels: tuple[str, str] | None = LABELS,
    ):
        if not fps > 0:
            raise InvalidArgumentError(f"fps must be positive, got {fps!r}")
        if overview_size is not None and not (
            len(overview_size) == 2 and all(isinstance(v, int) and v > 0 for v in overview_size)
        ):
            raise InvalidArgumentError(
                f"overview_size must be (width, height), positive integers, got {overview_size!r}"
            )
        if labels is not None and not (
            len(labels) == 2 and all(isinstance(t, str) for t in labels)
        ):
            raise InvalidArgumentError(f"labels must be two strings or None, got {labels!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.overview_size = overview_size
        self.labels = labels
        self.frames = 0
        self._writer = imageio.get_writer(self.path, fps=fps, macro_block_size=2)

    def add(self, overview: np.ndarray, viewpoint: np.ndarray) -> None:
        """Append one frame made of the two images."""
        self._writer.append_data(side_by_side(overview, viewpoint, self.labels))
        self.frames += 1

    def capture(self, env: gym.Env) -> None:
        """Append the env's current overview and viewpoint images."""
        base = env.unwrapped
        if not isinstance(base, MVSEnv):
            raise InvalidArgumentError(
                f"EpisodeVideo needs a drift_envs MVS environment, got {type(base).__name__}"
            )
        if self.overview_size is None:
            overview = env.render()
            if overview is None:
                raise InvalidArgumentError(
                    "EpisodeVideo(overview_size=None) needs an env with render_mode='rgb_array'"
                )
        else:
            overview = base.render_camera(scene.OVERVIEW_CAMERA, *self.overview_size)
        self.add(overview, base.render_viewpoint())

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> EpisodeVideo:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
