"""A mink task that keeps a camera image level and upright, whatever the camera looks at."""

from __future__ import annotations

import mujoco
import numpy as np
from mink import Configuration, Task
from mink.exceptions import TaskDefinitionError


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


class LevelTask(Task):
    r"""Drive the image roll of a camera frame to zero (image x horizontal, image y up).

    For a frame with rotation :math:`R` (MuJoCo camera convention: image x axis :math:`x =
    R e_1`, image up axis :math:`y = R e_2`) and the world up vector :math:`u`, the roll is

    .. math:: e(q) = \operatorname{atan2}(s, c), \quad s = x \cdot u, \quad c = y \cdot u.

    It is zero exactly when the image is level and upright, and :math:`\pm\pi` upside down, so
    (unlike a constraint :math:`x \cdot u = 0`) the upright image is the only stable solution.
    With :math:`J_\omega` the world-frame rotational Jacobian,
    :math:`\dot s = \omega \cdot (x \times u)` and :math:`\dot c = \omega \cdot (y \times u)`,
    hence :math:`J = \frac{c\,(x \times u) - s\,(y \times u)}{s^2 + c^2}^T J_\omega`. Only
    rotation about the gaze axis changes the roll, so the task composes with a look-at task
    (rank two) into a full camera orientation. When the camera looks straight along :math:`u`
    (:math:`s^2 + c^2 \to 0`) the roll is undefined and the task switches itself off.
    """

    k: int = 1

    def __init__(
        self,
        frame_name: str,
        frame_type: str = "site",
        cost: float = 1.0,
        gain: float = 1.0,
        lm_damping: float = 0.0,
        up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    ):
        if frame_type not in ("site", "body"):
            raise TaskDefinitionError(
                f"LevelTask frame_type must be 'site' or 'body', got {frame_type!r}"
            )
        up_vec = np.asarray(up, dtype=float)
        if up_vec.shape != (3,) or not np.linalg.norm(up_vec) > 0:
            raise TaskDefinitionError(f"LevelTask up must be a non-zero 3-vector, got {up!r}")
        if not cost >= 0:
            raise TaskDefinitionError(f"LevelTask cost must be >= 0, got {cost}")
        super().__init__(cost=np.array([float(cost)]), gain=gain, lm_damping=lm_damping)
        self.frame_name = frame_name
        self.frame_type = frame_type
        self.up = up_vec / np.linalg.norm(up_vec)
        self._frame_id: int | None = None
        self._jac_rot: np.ndarray | None = None

    def _resolve(self, model: mujoco.MjModel) -> int:
        if self._frame_id is None:
            kind = (
                mujoco.mjtObj.mjOBJ_SITE if self.frame_type == "site" else mujoco.mjtObj.mjOBJ_BODY
            )
            frame_id = mujoco.mj_name2id(model, kind, self.frame_name)
            if frame_id < 0:
                raise TaskDefinitionError(
                    f"LevelTask: no {self.frame_type} named {self.frame_name!r}"
                )
            self._frame_id = frame_id
            self._jac_rot = np.zeros((3, model.nv))
        return self._frame_id

    def _error_and_jacobian(self, configuration: Configuration) -> tuple[np.ndarray, np.ndarray]:
        model, data = configuration.model, configuration.data
        frame_id = self._resolve(model)
        jac_rot = self._jac_rot
        assert jac_rot is not None
        if self.frame_type == "site":
            rot = data.site_xmat[frame_id].reshape(3, 3)
            mujoco.mj_jacSite(model, data, None, jac_rot, frame_id)
        else:
            rot = data.xmat[frame_id].reshape(3, 3)
            mujoco.mj_jacBody(model, data, None, jac_rot, frame_id)
        x_axis, y_axis = rot[:, 0], rot[:, 1]
        s, c = float(x_axis @ self.up), float(y_axis @ self.up)
        norm_sq = s * s + c * c
        if norm_sq < 1e-6:  # gaze along the up axis: roll undefined
            return np.zeros(1), np.zeros((1, model.nv))
        direction = (c * cross3(x_axis, self.up) - s * cross3(y_axis, self.up)) / norm_sq
        return np.array([np.arctan2(s, c)]), (direction @ jac_rot)[None, :]

    def compute_error(self, configuration: Configuration) -> np.ndarray:
        return self._error_and_jacobian(configuration)[0]

    def compute_jacobian(self, configuration: Configuration) -> np.ndarray:
        return self._error_and_jacobian(configuration)[1]

    def compute_qp_residual(
        self, configuration: Configuration
    ) -> tuple[np.ndarray, np.ndarray, float]:
        return self._weighted_residual(*self._error_and_jacobian(configuration))
