"""Scripted pick-and-place expert: a closed-loop state machine on the simulator's state."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from drift_envs import scene
from drift_envs.experts.base import ScriptedExpert
from drift_envs.tasks.pick_place import CUBE_HALF

if TYPE_CHECKING:
    from drift_envs.tasks.pick_place import PickPlaceTask

OPEN = scene.OPENING_RANGE[1]
CLOSED = 0.0
HOVER_HEIGHT = 0.10  # TCP height above the floor while moving over the cube
CARRY_HEIGHT = 0.12  # cube centre height while carrying
SPEED = 0.005  # m per control step (0.25 m/s)
FINE_SPEED = 0.003  # m per step close to the cube
YAW_SPEED = 0.05  # rad per step
ALIGN_XY = 0.006  # m: horizontal alignment before descending or placing
ALIGN_YAW = np.radians(4.0)
CLOSE_STEPS = 12  # steps the fingers get to close before a grasp is judged to have failed
CAMERA_POS = np.array([0.80, -0.25, 0.45])  # a viewpoint that sees the floor around the target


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

    Each :meth:`act` reads the cube, the TCP and the finger contacts from the simulator and
    picks the phase from them (carry if both pads touch the cube, otherwise approach, descend
    and close), so it can take over from any state: cube already grasped, dropped somewhere,
    gripper far away or closed. The only memory is the last commanded target (to move it at a
    bounded speed) and a short count of how long the fingers have been closing.
    """

    task: PickPlaceTask

    def reset(self) -> None:
        super().reset()
        self._yaw: float | None = None

    # ------------------------------------------------------------------ simulator reads

    def grasped(self) -> bool:
        """Both finger pads touch the cube."""
        return self._contacts.both(self.task.cube_geom)

    # ------------------------------------------------------------------------- policy

    def act(self) -> np.ndarray:
        env, task = self.env, self.task
        cube = task.cube_pos(env.data)
        cube_yaw = _cube_yaw(task.cube_quat(env.data))
        tcp, _ = env.tcp_pose()
        tcp_yaw = float(env.agent_pos_physical()[5])
        self._take_over(tcp)
        if self._yaw is None or abs(self._yaw - tcp_yaw) > 0.3:
            self._yaw = tcp_yaw

        if self.grasped():
            self._closing = 0
            goal, yaw, opening, speed = self._carry(cube, tcp)
        else:
            goal, yaw, opening, speed = self._pick(cube, cube_yaw, tcp)

        self._yaw += float(np.clip(_wrap_angle(yaw - self._yaw), -YAW_SPEED, YAW_SPEED))
        euler = np.array([0.0, 0.0, self._yaw])
        return self._command(goal, speed, euler, CAMERA_POS, SPEED, opening)

    def _carry(self, cube: np.ndarray, tcp: np.ndarray) -> tuple[np.ndarray, float, float, float]:
        """Holding the cube: lift, move over the target, lower, release."""
        grip_offset = tcp - cube  # keep the cube where it sits between the fingers
        target = self.task.target_pos
        error_xy = np.linalg.norm(target[:2] - cube[:2])
        yaw = self._yaw if self._yaw is not None else 0.0
        if error_xy > ALIGN_XY:
            if cube[2] < CARRY_HEIGHT - 0.03:  # lift before moving sideways
                goal = np.array([tcp[0], tcp[1], CARRY_HEIGHT + grip_offset[2] + 0.01])
                if cube[2] > CUBE_HALF + 0.03:  # clear of the floor: start moving
                    goal[:2] = target[:2] + grip_offset[:2]
            else:
                goal = np.array([*(target[:2] + grip_offset[:2]), CARRY_HEIGHT + grip_offset[2]])
            return goal, yaw, CLOSED, SPEED
        # Over the target: lower until the cube rests on the floor, then open.
        goal = np.array([*(target[:2] + grip_offset[:2]), CUBE_HALF + grip_offset[2]])
        opening = OPEN if cube[2] < CUBE_HALF + 0.004 else CLOSED
        return goal, yaw, opening, FINE_SPEED

    def _pick(
        self, cube: np.ndarray, cube_yaw: float, tcp: np.ndarray
    ) -> tuple[np.ndarray, float, float, float]:
        """Not holding the cube: open, hover over it, descend, close."""
        error_xy = np.linalg.norm(cube[:2] - tcp[:2])
        yaw_error = abs(_wrap_angle(cube_yaw - (self._yaw or 0.0)))
        hover = np.array([cube[0], cube[1], max(HOVER_HEIGHT, cube[2] + 0.07)])
        grasp = cube.copy()
        at_grasp = error_xy < 0.01 and abs(tcp[2] - grasp[2]) < 0.006

        if self._closing > 0 or (at_grasp and self.env.opening() > 0.9 * OPEN):
            # Close on the cube; give the fingers a few steps before judging the grasp.
            self._closing += 1
            if self._closing <= CLOSE_STEPS:
                return grasp, cube_yaw, CLOSED, FINE_SPEED
            self._closing = 0  # no grasp: open and start again from above
            return hover, cube_yaw, OPEN, FINE_SPEED
        if self.env.opening() < 0.9 * OPEN:  # closed on nothing: open where we are
            return tcp.copy(), cube_yaw, OPEN, FINE_SPEED
        low = tcp[2] < hover[2] - 0.01  # already descending: tolerate a little more
        if error_xy > (2 * ALIGN_XY if low else ALIGN_XY) or yaw_error > 2 * ALIGN_YAW:
            if tcp[2] < hover[2] - 0.02 and error_xy > 0.015:  # rise before moving sideways
                return np.array([tcp[0], tcp[1], hover[2]]), cube_yaw, OPEN, SPEED
            speed = SPEED if error_xy > 0.03 else FINE_SPEED
            return hover, cube_yaw, OPEN, speed
        return grasp, cube_yaw, OPEN, FINE_SPEED


def _wrap_angle(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)
