"""The layouts of the action spaces and of ``agent_pos``: names and bounds, normalised to [-1, 1].

Each dimension maps linearly from [-1, 1] to a fixed physical interval ``[low, high]``:
``physical = low + (a + 1) / 2 * (high - low)``. Positions are in metres in the world frame,
angles in radians (see :mod:`drift_envs.rotations` for the Euler convention), the opening in
metres between the finger pads. The end-effector bounds are fixed boxes around the workspace;
the joint bounds are read from the simulated model (``xarm7.xml``, ``rail.xml``). What an
action *does* is in :mod:`drift_envs.action_spaces`.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from drift_envs import scene
from drift_envs.scene import OPENING_RANGE

PI = float(np.pi)


@dataclass(frozen=True)
class ActionLayout:
    """Names and physical bounds of the dimensions of one action space (or of ``agent_pos``)."""

    name: str
    labels: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray

    def __post_init__(self) -> None:
        for arr in (self.low, self.high):
            arr.setflags(write=False)

    @property
    def dim(self) -> int:
        return len(self.labels)

    def to_physical(self, normalised: np.ndarray) -> np.ndarray:
        return self.low + (np.asarray(normalised, dtype=float) + 1.0) * 0.5 * (self.high - self.low)

    def to_normalised(self, physical: np.ndarray) -> np.ndarray:
        return 2.0 * (np.asarray(physical, dtype=float) - self.low) / (self.high - self.low) - 1.0

    def raised(self, height: float) -> ActionLayout:
        """The same layout with its world-z bounds (TCP and camera) shifted up by ``height``:
        the bounds of a scene whose rails stand on a counter ``height`` m high."""
        if height == 0.0:
            return self
        shift = np.array([height if label in _Z_LABELS else 0.0 for label in self.labels])
        return ActionLayout(self.name, self.labels, self.low + shift, self.high + shift)


def _layout(name: str, rows: list[tuple[str, float, float]]) -> ActionLayout:
    return ActionLayout(
        name,
        tuple(r[0] for r in rows),
        np.array([r[1] for r in rows], dtype=float),
        np.array([r[2] for r in rows], dtype=float),
    )


_Z_LABELS = ("tcp_z", "camera_z")
_TCP = [("tcp_x", 0.1, 0.8), ("tcp_y", -0.5, 0.5), ("tcp_z", 0.0, 0.6)]
_TCP_EULER = [("tcp_roll", -PI, PI), ("tcp_pitch", -PI, PI), ("tcp_yaw", -PI, PI)]
_CAMERA = [("camera_x", 0.35, 1.1), ("camera_y", -0.6, 0.6), ("camera_z", 0.15, 0.9)]
_CAMERA_EULER = [("camera_roll", -PI, PI), ("camera_pitch", -PI, PI), ("camera_yaw", -PI, PI)]
_OPENING = [("opening", *OPENING_RANGE)]

REDUCED_EE = _layout("reduced_ee", _TCP + _TCP_EULER + _CAMERA + _OPENING)
EE = _layout("ee", _TCP + _TCP_EULER + _CAMERA + _CAMERA_EULER + _OPENING)

# agent_pos has the reduced action's layout, measured, normalised with the same bounds.
AGENT_POS = REDUCED_EE

# The joint space's labels, in the order of scene.ROBOT_JOINTS (then the opening).
JOINT_LABELS = (
    "gripper_rail",
    "camera_rail",
    *(f"{arm}_{joint}" for arm in ("gripper_arm", "camera_arm") for joint in scene.ARM_JOINTS),
)


def joint_layout(model: mujoco.MjModel) -> ActionLayout:
    """The joint space's layout: both rails, both arms' joints 1-7 and the opening, with the
    joint ranges of ``model`` (the xArm7's from ``xarm7.xml``, the rails' from ``rail.xml``).

    A joint that turns more than a full turn (the xArm7's joints 1, 3, 5 and 7, +-2 pi) is
    narrowed to +-pi, so that one unit of action is not a full turn.
    """
    ranges = scene.joint_ranges(model, scene.ROBOT_JOINTS)
    full_turn = ranges[:, 1] - ranges[:, 0] > 2 * PI
    ranges[full_turn] = (-PI, PI)
    rows = [
        (label, float(low), float(high))
        for label, (low, high) in zip(JOINT_LABELS, ranges, strict=True)
    ]
    return _layout("joint", rows + _OPENING)
