"""Scripted pick-and-place expert: the grasp state machine on the cube."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np

from drift_envs.experts.base import (
    CLOSED,
    FINE_SPEED,
    OPEN,
    OPEN_ENOUGH,
    RESYNC_ANGLE,
    SPEED,
    TURN_SPEED,
    Move,
    ScriptedExpert,
)
from drift_envs.tasks.pick_place import CUBE_HALF

if TYPE_CHECKING:
    from drift_envs.tasks.pick_place import PickPlaceTask

HOVER_HEIGHT = 0.10  # TCP height above the floor while moving over the cube
CARRY_HEIGHT = 0.12  # cube centre height while carrying
ALIGN_XY = 0.006  # m: horizontal alignment before descending or placing
ALIGN_YAW = np.radians(4.0)
AT_GRASP_XY = 0.01  # m: close the fingers this near the cube's centre, horizontally
AT_GRASP_Z = 0.006  # m: and vertically


def _wrap_angle(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def _wrap_quarter(angle: float) -> float:
    """A cube's yaw modulo its quarter-turn symmetry, in [-pi/4, pi/4)."""
    return float((angle + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def _cube_yaw(quat: np.ndarray) -> float:
    """Yaw of the cube face closest to world x (the cube may be tilted; use its x axis)."""
    w, x, y, z = quat
    xaxis = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    yaxis = np.array([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)])
    # Use whichever of the cube's x and y axes is closer to horizontal.
    axis = xaxis if abs(xaxis[2]) <= abs(yaxis[2]) else yaxis
    return _wrap_quarter(float(np.arctan2(axis[1], axis[0])))


class PickPlaceExpert(ScriptedExpert):
    """Grasp the cube from above, carry it over the target, lower it and let go.

    The phases of :class:`drift_envs.experts.base.ScriptedExpert` on the cube: hold = carry
    (lift, move over the target, lower, open); approach = open if closed on nothing, rise
    before moving sideways, hover over the cube turned to its yaw, descend; a failed grasp
    goes back up to the hover point. It acts from any state: cube already grasped, dropped
    somewhere, gripper far away or closed. The gripper stays pointing down; its orientation
    is the yaw alone.
    """

    task: PickPlaceTask
    #: A viewpoint that sees the floor around the target.
    camera_goal: ClassVar[np.ndarray] = np.array([0.80, -0.25, 0.45])

    def reset(self) -> None:
        super().reset()
        self._yaw: float | None = None  # commanded TCP yaw

    @property
    def object_geom(self) -> int:
        return self.task.cube_geom

    def grasped(self) -> bool:
        """Both finger pads touch the cube (:meth:`holding`)."""
        return self.holding()

    # ------------------------------------------------------------------- orientation

    def _resync_orientation(self, tcp_rot: np.ndarray) -> None:
        tcp_yaw = float(self.env.agent_pos_physical()[5])
        if self._yaw is None or abs(self._yaw - tcp_yaw) > RESYNC_ANGLE:
            self._yaw = tcp_yaw

    def _turn(self, orientation: float) -> np.ndarray:
        assert self._yaw is not None
        self._yaw += float(np.clip(_wrap_angle(orientation - self._yaw), -TURN_SPEED, TURN_SPEED))
        return np.array([0.0, 0.0, self._yaw])

    # ------------------------------------------------------------------------- moves

    def _cube(self) -> tuple[np.ndarray, float]:
        data = self.env.data
        return self.task.cube_pos(data), _cube_yaw(self.task.cube_quat(data))

    def _hover(self, cube: np.ndarray) -> np.ndarray:
        return np.array([cube[0], cube[1], max(HOVER_HEIGHT, cube[2] + 0.07)])

    def _grasp_pose(self) -> tuple[np.ndarray, float]:
        return self._cube()

    def _at_grasp(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> bool:
        cube, _ = self._cube()
        return bool(
            np.linalg.norm(cube[:2] - tcp[:2]) < AT_GRASP_XY and abs(tcp[2] - cube[2]) < AT_GRASP_Z
        )

    def _hold(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> Move:
        """Holding the cube: lift, move over the target, lower, release."""
        cube, _ = self._cube()
        grip_offset = tcp - cube  # keep the cube where it sits between the fingers
        target = self.task.target_pos
        error_xy = np.linalg.norm(target[:2] - cube[:2])
        yaw = self._yaw if self._yaw is not None else 0.0
        carry = self._carry_height(cube)
        if error_xy > ALIGN_XY:
            if cube[2] < carry - 0.03:  # lift before moving sideways
                goal = np.array([tcp[0], tcp[1], carry + grip_offset[2] + 0.01])
                if cube[2] > self._sideways_from(carry):  # clear of the floor: start moving
                    goal[:2] = target[:2] + grip_offset[:2]
            else:
                goal = np.array([*(target[:2] + grip_offset[:2]), carry + grip_offset[2]])
            return Move(goal, yaw, CLOSED, SPEED)
        # Over the target: lower until the cube rests on the floor, then open.
        goal = np.array([*(target[:2] + grip_offset[:2]), CUBE_HALF + grip_offset[2]])
        opening = OPEN if cube[2] < CUBE_HALF + 0.004 else CLOSED
        return Move(goal, yaw, opening, FINE_SPEED)

    def _carry_height(self, cube: np.ndarray) -> float:
        """The cube centre's height while carrying it to the target."""
        return CARRY_HEIGHT

    def _sideways_from(self, carry: float) -> float:
        """The cube centre's height from which the lift may move towards the target."""
        return CUBE_HALF + 0.03

    def _after_failed_grasp(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> Move:
        """Closed on nothing: open and start again from above."""
        cube, cube_yaw = self._cube()
        return Move(self._hover(cube), cube_yaw, OPEN, FINE_SPEED)

    def _approach(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> Move:
        """Not holding the cube: open, hover over it turned to its yaw, descend."""
        cube, cube_yaw = self._cube()
        if self.env.opening() < OPEN_ENOUGH:  # closed on nothing: open where we are
            return Move(tcp.copy(), cube_yaw, OPEN, FINE_SPEED)
        error_xy = np.linalg.norm(cube[:2] - tcp[:2])
        yaw_error = abs(_wrap_angle(cube_yaw - (self._yaw or 0.0)))
        hover = self._hover(cube)
        low = tcp[2] < hover[2] - 0.01  # already descending: tolerate a little more
        if error_xy > (2 * ALIGN_XY if low else ALIGN_XY) or yaw_error > 2 * ALIGN_YAW:
            if tcp[2] < hover[2] - 0.02 and error_xy > 0.015:  # rise before moving sideways
                return Move(np.array([tcp[0], tcp[1], hover[2]]), cube_yaw, OPEN, SPEED)
            speed = SPEED if error_xy > 0.03 else FINE_SPEED
            return Move(hover, cube_yaw, OPEN, speed)
        return Move(cube.copy(), cube_yaw, OPEN, FINE_SPEED)
