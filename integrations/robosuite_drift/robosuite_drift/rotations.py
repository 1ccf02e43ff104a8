"""Quaternions as the wrapper and its experts use them: (x, y, z, w), scalar last, as robosuite's
observations write them, with the sign chosen so that equal rotations read as equal numbers.

A rotation has two quaternions, ``q`` and ``-q``. A policy that predicts quaternions learns
one of them only if the data always shows the same one, so every quaternion the environment
reports is put on one side of a reference: the gripper's on the side of :data:`GRIPPER_DOWN`
(every top-down grasp, whatever its yaw below half a turn, reads with a positive dot product
with it), an object's with ``w >= 0``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

#: The gripper pointing straight down, its fingers closing along the world's y axis (its own x
#: axis): its frame's x axis is the world's y, its y the world's x, its z points down (the
#: Panda's start pose in robosuite, up to the start's joint noise).
GRIPPER_DOWN_MATRIX = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
GRIPPER_DOWN = Rotation.from_matrix(GRIPPER_DOWN_MATRIX).as_quat()


def same_side(quat: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``quat`` or ``-quat``, whichever has a non-negative dot product with ``reference``."""
    quat = np.asarray(quat, dtype=np.float64)
    return -quat if float(np.dot(quat, reference)) < 0.0 else quat


def scalar_positive(quat: np.ndarray) -> np.ndarray:
    """``quat`` or ``-quat``, whichever has ``w >= 0`` (an object's orientation)."""
    quat = np.asarray(quat, dtype=np.float64)
    return -quat if quat[3] < 0.0 else quat


def from_wxyz(quat: np.ndarray) -> np.ndarray:
    """MuJoCo's (w, x, y, z) as (x, y, z, w)."""
    return np.asarray(quat, dtype=np.float64)[[1, 2, 3, 0]]


def matrix_to_quat(matrix: np.ndarray) -> np.ndarray:
    """A rotation matrix as a unit quaternion (x, y, z, w)."""
    return Rotation.from_matrix(np.asarray(matrix, dtype=np.float64).reshape(3, 3)).as_quat()


def axis_of(quat: np.ndarray, index: int) -> np.ndarray:
    """Axis ``index`` (0: x, 1: y, 2: z) of the frame ``quat`` turns the world's into."""
    return Rotation.from_quat(quat).as_matrix()[:, index]


def yaw_of(quat: np.ndarray) -> float:
    """The heading of an upright object: the angle about the world's z axis of its x axis."""
    x_axis = axis_of(quat, 0)
    return float(np.arctan2(x_axis[1], x_axis[0]))


def gripper_down(yaw: float) -> np.ndarray:
    """:data:`GRIPPER_DOWN` turned by ``yaw`` about the world's vertical, on its side."""
    turned = Rotation.from_euler("z", yaw) * Rotation.from_matrix(GRIPPER_DOWN_MATRIX)
    return same_side(turned.as_quat(), GRIPPER_DOWN)


def rotation_to(target: np.ndarray, current_matrix: np.ndarray) -> np.ndarray:
    """The rotation vector (axis times angle, world frame) that turns ``current_matrix``
    into the orientation of the quaternion ``target``: ``R_target = exp(v) R_current``."""
    error = Rotation.from_quat(target) * Rotation.from_matrix(current_matrix).inv()
    return error.as_rotvec()
