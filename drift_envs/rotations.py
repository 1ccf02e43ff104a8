"""Rotation helpers and the reference orientations of the action spaces.

Orientations in the action spaces are Euler angles *relative to a reference pose*, so that the
usual pose reads near zero and stays far from the Euler singularity (pitch = +-90 deg):

- gripper: relative to the top-down grasp (TCP z axis pointing at the floor, fingers opening
  along world y);
- camera (``"ee"`` space only): relative to a level camera looking along world -x, from the
  camera rail towards the workspace.

The angles (roll, pitch, yaw) are extrinsic rotations about the world x, y and z axes, in that
order, applied to the reference: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll) @ R_ref``. A pure yaw
turns the grasp about the vertical, which is what top-down grasps of a rotated cube need.
"""

from __future__ import annotations

import numpy as np

# Columns are the TCP frame's axes in world coordinates: x = world y (finger travel),
# y = world x, z = -world z (approach direction, down).
GRIPPER_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
GRIPPER_DOWN.setflags(write=False)

# MuJoCo camera frame (looks along -z, image x right, image y up) looking along world -x:
# x = world y, y = world z, z = world x.
CAMERA_FORWARD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
CAMERA_FORWARD.setflags(write=False)

WORLD_UP = np.array([0.0, 0.0, 1.0])
WORLD_UP.setflags(write=False)


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The cross product of two 3-vectors (a few times faster than ``np.cross`` for one pair,
    which matters in the IK's inner loop)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def euler_to_matrix(euler: np.ndarray) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` for ``euler = (roll, pitch, yaw)`` in radians."""
    roll, pitch, yaw = (float(v) for v in euler)
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_euler(rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix`; angles in (-pi, pi], pitch in [-pi/2, pi/2]."""
    pitch = np.arcsin(np.clip(-rot[2, 0], -1.0, 1.0))
    roll = np.arctan2(rot[2, 1], rot[2, 2])
    yaw = np.arctan2(rot[1, 0], rot[0, 0])
    return np.array([roll, pitch, yaw])


def relative_euler(rot: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Euler angles of ``rot`` relative to ``reference`` (``rot = R(euler) @ reference``)."""
    return matrix_to_euler(rot @ reference.T)


def from_relative_euler(euler: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Rotation matrix ``R(euler) @ reference``."""
    return euler_to_matrix(euler) @ reference


def level_look_at(eye: np.ndarray, point: np.ndarray) -> np.ndarray:
    """MuJoCo camera frame at ``eye`` looking at ``point`` with a level image (no roll).

    The image x axis is horizontal; the image y axis points up as far as the gaze allows.
    For a vertical gaze (no horizontal direction defined) the image x axis is world y.
    """
    gaze = np.asarray(point, dtype=float) - np.asarray(eye, dtype=float)
    norm = np.linalg.norm(gaze)
    if norm < 1e-9:
        return CAMERA_FORWARD.copy()
    gaze = gaze / norm
    right = np.cross(gaze, WORLD_UP)
    rnorm = np.linalg.norm(right)
    right = np.array([0.0, 1.0, 0.0]) if rnorm < 1e-9 else right / rnorm
    z_axis = -gaze
    y_axis = np.cross(z_axis, right)
    return np.column_stack([right, y_axis, z_axis])


def rotation_vector(rot: np.ndarray) -> np.ndarray:
    """The axis times the angle (rad, in [0, pi]) of the rotation matrix ``rot``."""
    rot = np.asarray(rot, dtype=float)
    angle = float(np.arccos(np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)))
    if angle < 1e-9:
        return np.zeros(3)
    if angle > np.pi - 1e-4:  # sin(angle) vanishes: take the axis from R = 2 a a^T - I
        outer = 0.5 * (rot + np.eye(3))
        i = int(np.argmax(np.diag(outer)))
        axis = outer[:, i] / np.sqrt(outer[i, i])
        return angle * axis / np.linalg.norm(axis)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    return angle * axis / (2.0 * np.sin(angle))


def rotation_from_vector(vector: np.ndarray) -> np.ndarray:
    """The rotation by ``|vector|`` rad about ``vector`` (Rodrigues' formula)."""
    vector = np.asarray(vector, dtype=float)
    angle = float(np.linalg.norm(vector))
    if angle < 1e-12:
        return np.eye(3)
    k = vector / angle
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * cross + (1.0 - np.cos(angle)) * cross @ cross


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (rad) of the rotation that takes orientation ``a`` to ``b``."""
    return float(np.linalg.norm(rotation_vector(np.asarray(a).T @ np.asarray(b))))


def rotate_towards(current: np.ndarray, goal: np.ndarray, max_angle: float) -> np.ndarray:
    """``current`` turned towards ``goal`` by at most ``max_angle`` rad (along the geodesic)."""
    step = rotation_vector(np.asarray(current).T @ np.asarray(goal))
    angle = float(np.linalg.norm(step))
    if angle > max_angle:
        step *= max_angle / angle
    return np.asarray(current) @ rotation_from_vector(step)
