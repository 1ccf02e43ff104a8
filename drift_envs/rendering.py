"""Offscreen rendering of one camera at one image size, fast by default.

Software OpenGL (Mesa on a CPU) spends most of a frame on shadows and multisampling: about
45 ms per frame with them here, a few ms for a small frame without. ``quality="fast"`` turns
both off (and reflections) and tessellates the capsules and cylinders more coarsely (12
slices, 8 stacks instead of 28 and 16: half the cost of a 96 x 96 frame, invisible at that
size); ``"pretty"`` keeps MuJoCo's defaults for videos.
"""

from __future__ import annotations

import mujoco
import numpy as np

from drift_envs._headless import check_can_render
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
    fast = quality == "fast"
    model.vis.quality.offsamples = 0 if fast else 4
    model.vis.quality.numslices = 12 if fast else 28
    model.vis.quality.numstacks = 8 if fast else 16


def ensure_offscreen_size(model: mujoco.MjModel, width: int, height: int) -> None:
    """Enlarge the offscreen buffer, if needed, for a renderer made after this call."""
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)


class CameraView:
    """Renders ``camera`` at ``width`` x ``height`` into a fresh uint8 (H, W, 3) array."""

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int, quality: str):
        check_can_render(mujoco)  # a clear error rather than GLFW's, see drift_envs._headless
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


class SegmentationView:
    """Renders ``camera``'s segmentation pass at ``width`` x ``height``: per pixel, the id of
    the geom it shows, or -1 (background, or a site, a tendon or another non-geom element).

    Only what the camera sees counts: a geom hidden behind another is absent. The pass uses
    the same geom groups as the colour image, so the counts match what a policy sees."""

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int):
        check_can_render(mujoco)
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        self._renderer.enable_segmentation_rendering()
        self._camera = model.camera(camera).id

    def geom_ids(self, data: mujoco.MjData) -> np.ndarray:
        """int32 (height, width): the geom id seen at each pixel, -1 where no geom is."""
        self._renderer.update_scene(data, camera=self._camera)
        segmentation = self._renderer.render()
        is_geom = segmentation[:, :, 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        return np.where(is_geom, segmentation[:, :, 0], -1)

    def close(self) -> None:
        self._renderer.close()
