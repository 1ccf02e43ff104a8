"""How much of a task's object and target the arm camera shows: pixels counted in the
``viewpoint`` camera's segmentation pass, at the observation's image size.

Each task names the geoms of the object to grasp (:attr:`Task.object_geoms`) and of its
target (:attr:`Task.target_geoms`); the environment reports the counts as
``info["object_pixels"]`` and ``info["target_pixels"]`` on reset and on every step, so that
camera use can be measured (is the object in view? for how many steps?) whatever the
observation type.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from drift_envs.errors import InvalidArgumentError
from drift_envs.rendering import SegmentationView

#: The info keys, and the Task attribute naming each one's geoms.
VISIBILITY_KEYS = {"object_pixels": "object_geoms", "target_pixels": "target_geoms"}
#: A count of at least this many pixels is "in view": the object shows enough to be seen at
#: the default 96 x 96 image size (a threshold in pixels, so it means less at larger images).
IN_VIEW_PIXELS = 20


def geom_ids(model: mujoco.MjModel, names: Sequence[str], what: str) -> np.ndarray:
    """The ids of the geoms ``names`` (``what`` names the list in the error)."""
    if not names:
        raise InvalidArgumentError(f"{what} must name at least one geom, got {tuple(names)!r}")
    geom = mujoco.mjtObj.mjOBJ_GEOM
    missing = [name for name in names if mujoco.mj_name2id(model, geom, name) < 0]
    if missing:
        raise InvalidArgumentError(f"{what} names geoms the model does not have: {missing}")
    return np.array([model.geom(name).id for name in names], dtype=np.int32)


class VisibilityCounter:
    """Pixels of each named group of geoms in one camera's image.

    Args:
        model: the simulation model.
        camera: the camera whose image is counted.
        width, height: the image size (the observation's, so a count is what a policy sees).
        groups: info key -> geom names, e.g. ``{"object_pixels": ("cube",)}``.

    The renderer (an OpenGL context) is made on first use, in the process that counts."""

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str,
        width: int,
        height: int,
        groups: dict[str, Sequence[str]],
    ):
        self._model, self._camera, self._size = model, camera, (width, height)
        self._groups = {key: geom_ids(model, names, key) for key, names in groups.items()}
        self._view: SegmentationView | None = None

    def count(self, data: mujoco.MjData) -> dict[str, int]:
        """Per group, the pixels of the current image that show one of its geoms."""
        if self._view is None:
            self._view = SegmentationView(self._model, self._camera, *self._size)
        seen = self._view.geom_ids(data)
        return {key: int(np.isin(seen, ids).sum()) for key, ids in self._groups.items()}

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_view"] = None  # a copy makes its own renderer
        return state

    def close(self) -> None:
        if self._view is not None:
            self._view.close()
            self._view = None
