"""A mink task that keeps a camera image level and upright, whatever the camera looks at."""

from __future__ import annotations

import mujoco
import numpy as np
from mink import Configuration, Task, TaskDefinitionError

from drift_envs.ik.image_roll import image_roll


class LevelTask(Task):
    """Drive the image roll of a camera frame to zero (image x horizontal, image y up).

    The error is :func:`drift_envs.ik.image_roll.image_roll` of the frame's rotation, its
    Jacobian the roll's gradient times the frame's rotational Jacobian. When the roll is
    undefined (the camera looks straight along ``up``) the task switches itself off.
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
        roll = image_roll(rot, self.up)
        if roll is None:
            return np.zeros(1), np.zeros((1, model.nv))
        angle, gradient = roll
        return np.array([angle]), (gradient @ jac_rot)[None, :]

    def compute_error(self, configuration: Configuration) -> np.ndarray:
        return self._error_and_jacobian(configuration)[0]

    def compute_jacobian(self, configuration: Configuration) -> np.ndarray:
        return self._error_and_jacobian(configuration)[1]

    def compute_qp_residual(
        self, configuration: Configuration
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """The residual in mink's convention (``BaseTask.compute_qp_residual``): the
        cost-weighted Jacobian, the cost-weighted error ``cost * (-gain * e)`` and the
        Levenberg-Marquardt term, from one evaluation of the roll."""
        error, jacobian = self._error_and_jacobian(configuration)
        weighted_error = self.cost * (-self.gain * error)
        weighted_jacobian = self.cost[:, None] * jacobian
        mu = self.lm_damping * float(weighted_error @ weighted_error)
        return weighted_jacobian, weighted_error, mu
