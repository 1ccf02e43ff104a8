"""Scripted microwave expert: grasp the door's handle and pull it round the hinge."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from drift_envs import scene
from drift_envs.experts.base import ScriptedExpert
from drift_envs.rotations import (
    GRIPPER_DOWN,
    relative_euler,
    rotate_towards,
    rotation_angle,
    rotation_from_vector,
)
from drift_envs.tasks.microwave import COUNTER_HEIGHT, OVEN_TOP

if TYPE_CHECKING:
    from drift_envs.tasks.microwave import MicrowaveTask

OPEN = scene.OPENING_RANGE[1]
CLOSED = 0.0
SPEED = 0.005  # m per control step (0.25 m/s)
FINE_SPEED = 0.003  # m per step near the handle
TURN_SPEED = 0.05  # rad per step (2.5 rad/s)
APPROACH = 0.10  # m: the pre-grasp point, in front of the bar along the grasp frame's -z
FRONT = -0.08  # m: grasp-frame z below which nothing of the oven or door is ahead
HANDLE_STANDOFF = 0.045  # m: the door's face lies this far behind the bar's axis
CORRIDOR = 0.012  # m: lateral tolerance of the straight approach to the bar
AT_GRASP = 0.006  # m: close the fingers this near the grasp point
ALIGNED = np.radians(8.0)  # orientation error allowed on the approach
CLOSE_STEPS = 12  # steps the fingers get to close before a grasp is judged to have failed
PULL_LEAD = 0.08  # rad: the handle pose aimed at, this far ahead of the door's angle
ABOVE = OVEN_TOP + 0.11  # m above the counter: the TCP clears the oven's top
OVEN_HALF_WIDTH = 0.25  # m (x), and the depth the door may swing out to, for routing
SIDE_MARGIN = 0.05  # m: clear of the oven's side walls (the hand is about 0.06 m wide)
# A viewpoint above the oven's front right: it sees the handle, the hand and the door's edge.
CAMERA_POS = np.array([0.75, -0.35, COUNTER_HEIGHT + 0.50])


class MicrowaveExpert(ScriptedExpert):
    """Grasp the handle bar from the front, close, pull the handle along its arc.

    Every :meth:`act` reads the door's angle, the handle's grasp frame, the TCP and the
    finger contacts, and picks the phase from them: pull while both pads hold the bar;
    otherwise open the fingers, get in front of the door (out from beside, over the top or
    straight back, whichever is clear), turn to face the bar, move to a point 0.1 m in front
    of it, straight in, and close. So it takes over from any state: door ajar or half open,
    gripper anywhere, turned any way, closed or holding the bar. Its only memory is the last
    commanded pose (moved at bounded speed) and a count of how long the fingers have been
    closing.
    """

    task: MicrowaveTask

    def reset(self) -> None:
        super().reset()
        self._rot: np.ndarray | None = None  # commanded TCP orientation

    def holding(self) -> bool:
        """Both finger pads touch the handle bar."""
        return self._contacts.both(self.task.handle_geom)

    def handle_frame_at(self, opening: float) -> tuple[np.ndarray, np.ndarray]:
        """The handle's grasp frame were the door opened by ``opening`` rad."""
        data = self.env.data
        pos, rot = self.task.handle_frame(data)
        turn = rotation_from_vector([0.0, 0.0, -(opening - self.task.door_opening(data))])
        hinge = self.task.hinge_point(data)
        return hinge + turn @ (pos - hinge), turn @ rot

    # ------------------------------------------------------------------------- policy

    def act(self) -> np.ndarray:
        env = self.env
        tcp, tcp_rot = env.tcp_pose()
        self._take_over(tcp)
        if self._rot is None or rotation_angle(self._rot, tcp_rot) > 0.3:
            self._rot = tcp_rot

        if self.holding():
            self._closing = 0
            goal, goal_rot = self.handle_frame_at(self.task.door_opening(env.data) + PULL_LEAD)
            opening, speed = CLOSED, SPEED
        else:
            goal, goal_rot, opening, speed = self._reach(tcp, tcp_rot)

        self._rot = rotate_towards(self._rot, goal_rot, TURN_SPEED)
        euler = relative_euler(self._rot, GRIPPER_DOWN)
        return self._command(goal, speed, euler, CAMERA_POS, SPEED, opening)

    def _reach(
        self, tcp: np.ndarray, tcp_rot: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float, float]:
        """Not holding the bar: open, get in front of the door, line up, go in, close."""
        env, task = self.env, self.task
        grasp, grasp_rot = task.handle_frame(env.data)
        local = grasp_rot.T @ (tcp - grasp)  # x up, y along the bar, z into the door
        aligned = rotation_angle(tcp_rot, grasp_rot) < ALIGNED
        at_grasp = aligned and np.linalg.norm(local) < AT_GRASP

        if self._closing > 0 or (at_grasp and env.opening() > 0.9 * OPEN):
            # Close on the bar; give the fingers a few steps before judging the grasp.
            self._closing += 1
            if self._closing <= CLOSE_STEPS:
                return grasp, grasp_rot, CLOSED, FINE_SPEED
            self._closing = 0  # no grasp: open and back off to the pre-grasp point
        pre_grasp = grasp - APPROACH * grasp_rot[:, 2]
        # Open while moving: fingers pressed against something may take a while to open.
        in_corridor = (
            env.opening() > 0.9 * OPEN
            and aligned
            and np.hypot(local[0], local[1]) < CORRIDOR
            and -APPROACH - 0.01 < local[2] < 0.01
        )
        if in_corridor:
            return grasp, grasp_rot, OPEN, FINE_SPEED
        if local[2] < FRONT:  # nothing ahead: line up in front of the bar
            near = np.linalg.norm(tcp - pre_grasp) < 0.03
            return pre_grasp, grasp_rot, OPEN, FINE_SPEED if near else SPEED
        return self._way_out(tcp, local, grasp_rot, pre_grasp), grasp_rot, OPEN, SPEED

    def _way_out(
        self, tcp: np.ndarray, local: np.ndarray, grasp_rot: np.ndarray, pre_grasp: np.ndarray
    ) -> np.ndarray:
        """A waypoint that leads from beside, above, behind or close to the door to its front."""
        oven_pos = self.task.oven_pos(self.env.data)
        oven = tcp - oven_pos  # the oven is not turned
        left = oven_pos[0] - OVEN_HALF_WIDTH - SIDE_MARGIN - 0.04
        if abs(oven[0]) > OVEN_HALF_WIDTH + SIDE_MARGIN:
            # Beside the oven: move across to the front at this height.
            return np.array([tcp[0], pre_grasp[1], tcp[2]])
        if oven[2] > ABOVE:
            # Above the oven: out to its left (the gripper arm's side), where the arm's
            # links come off its top as well, then to the front.
            return np.array([left, tcp[1], tcp[2]])
        if local[2] < HANDLE_STANDOFF:
            # In front of the door but close to it.
            if abs(local[0]) < 0.045 and abs(local[1]) < 0.08 and local[2] > -0.05:
                # Around the bar (fingers behind it): get clear of it vertically first.
                side = 1.0 if local[0] >= 0 else -1.0
                return tcp + grasp_rot[:, 0] * side * 0.06
            return tcp - grasp_rot[:, 2] * 0.12  # straight back
        if oven[0] < -OVEN_HALF_WIDTH:  # behind the door's plane, just left of the oven
            return np.array([left, tcp[1], tcp[2]])
        # Behind the door's plane (on or behind the oven): rise over the top.
        return np.array([tcp[0], tcp[1], oven_pos[2] + ABOVE + 0.02])
