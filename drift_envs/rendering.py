"""Offscreen rendering of one camera at one image size, fast by default.

Software OpenGL (Mesa on a CPU) spends most of a frame on shadows and multisampling: about
45 ms per frame with them here, about 1 ms for a small frame without. ``quality="fast"`` turns
both off (and reflections); ``"pretty"`` keeps MuJoCo's defaults for videos.
"""

from __future__ import annotations

import mujoco
import numpy as np

from drift_envs.errors import InvalidArgumentError

QUALITIES = ("fast", "pretty")


def prepare_model_for_rendering(
    model: mujoco.MjModel, quality: str, sizes: list[tuple[int, int]]
) -> None:
    """Set the offscreen buffer size and multisampling before any renderer is created."""
    if quality not in QUALITIES:
        raise InvalidArgumentError(f"render_quality must be one of {QUALITIES}, got {quality!r}")
    model.vis.global_.offwidth = max([model.vis.global_.offwidth, *(w for w, _ in sizes)])
    model.vis.global_.offheight = max([model.vis.global_.offheight, *(h for _, h in sizes)])
    model.vis.quality.offsamples = 0 if quality == "fast" else 4


class CameraView:
    """Renders ``camera`` at ``width`` x ``height`` into a fresh uint8 (H, W, 3) array."""

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int, quality: str):
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        self._camera = model.camera(camera).id
        fast = quality == "fast"
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = not fast
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = not fast

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, camera=self._camera)
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()
