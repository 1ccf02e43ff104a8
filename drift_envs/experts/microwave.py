"""Scripted microwave expert: grasp the door's handle and pull it round the hinge."""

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

APPROACH = 0.10  # m: the pre-grasp point, in front of the bar along the grasp frame's -z
FRONT = -0.08  # m: grasp-frame z below which nothing of the oven or door is ahead
HANDLE_STANDOFF = 0.045  # m: the door's face lies this far behind the bar's axis
CORRIDOR = 0.012  # m: lateral tolerance of the straight approach to the bar
AT_GRASP = 0.006  # m: close the fingers this near the grasp point
ALIGNED = np.radians(8.0)  # orientation error allowed on the approach
PULL_LEAD = 0.08  # rad: the handle pose aimed at, this far ahead of the door's angle
ABOVE = OVEN_TOP + 0.11  # m above the counter: the TCP clears the oven's top
OVEN_HALF_WIDTH = 0.25  # m (x), and the depth the door may swing out to, for routing
SIDE_MARGIN = 0.05  # m: clear of the oven's side walls (the hand is about 0.06 m wide)


class MicrowaveExpert(ScriptedExpert):
    """Grasp the handle bar from the front, close, pull the handle along its arc.

    The phases of :class:`drift_envs.experts.base.ScriptedExpert` on the handle bar: hold =
    pull the grasp point round the hinge, aiming :data:`PULL_LEAD` ahead of the door's angle;
    approach = open the fingers, get in front of the door (out from beside, over the top or
    straight back, whichever is clear), turn to face the bar, move to a point 0.1 m in front
    of it, straight in. A failed grasp approaches again. It acts from any state: door ajar or
    half open, gripper anywhere, turned any way, closed or holding the bar.
    """

    task: MicrowaveTask
    #: A viewpoint above the oven's front right: it sees the handle, the hand and the door.
    camera_goal: ClassVar[np.ndarray] = np.array([0.75, -0.35, COUNTER_HEIGHT + 0.50])

    def reset(self) -> None:
        super().reset()
        self._rot: np.ndarray | None = None  # commanded TCP orientation

    @property
    def object_geom(self) -> int:
        return self.task.handle_geom

    def handle_frame_at(self, opening: float) -> tuple[np.ndarray, np.ndarray]:
        """The handle's grasp frame were the door opened by ``opening`` rad."""
        data = self.env.data
        pos, rot = self.task.handle_frame(data)
        turn = rotation_from_vector([0.0, 0.0, -(opening - self.task.door_opening(data))])
        hinge = self.task.hinge_point(data)
        return hinge + turn @ (pos - hinge), turn @ rot

    # ------------------------------------------------------------------- orientation

    def _resync_orientation(self, tcp_rot: np.ndarray) -> None:
        if self._rot is None or rotation_angle(self._rot, tcp_rot) > RESYNC_ANGLE:
            self._rot = tcp_rot

    def _turn(self, orientation: np.ndarray) -> np.ndarray:
        assert self._rot is not None
        self._rot = rotate_towards(self._rot, orientation, TURN_SPEED)
        return relative_euler(self._rot, GRIPPER_DOWN)

    # ------------------------------------------------------------------------- moves

    def _grasp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.task.handle_frame(self.env.data)

    def _local(self, tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The grasp frame (position, rotation) and the TCP in it: x up, y along the bar,
        z into the door."""
        grasp, grasp_rot = self.task.handle_frame(self.env.data)
        return grasp, grasp_rot, grasp_rot.T @ (tcp - grasp)

    def _at_grasp(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> bool:
        _, grasp_rot, local = self._local(tcp)
        aligned = rotation_angle(tcp_rot, grasp_rot) < ALIGNED
        return bool(aligned and np.linalg.norm(local) < AT_GRASP)

    def _hold(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> Move:
        goal, goal_rot = self.handle_frame_at(self.task.door_opening(self.env.data) + PULL_LEAD)
        return Move(goal, goal_rot, CLOSED, SPEED)

    def _approach(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> Move:
        """Not holding the bar: open, get in front of the door, line up, go in."""
        grasp, grasp_rot, local = self._local(tcp)
        aligned = rotation_angle(tcp_rot, grasp_rot) < ALIGNED
        pre_grasp = grasp - APPROACH * grasp_rot[:, 2]
        # Open while moving: fingers pressed against something may take a while to open.
        in_corridor = (
            self.env.opening() > OPEN_ENOUGH
            and aligned
            and np.hypot(local[0], local[1]) < CORRIDOR
            and -APPROACH - 0.01 < local[2] < 0.01
        )
        if in_corridor:
            return Move(grasp, grasp_rot, OPEN, FINE_SPEED)
        if local[2] < FRONT:  # nothing ahead: line up in front of the bar
            near = np.linalg.norm(tcp - pre_grasp) < 0.03
            return Move(pre_grasp, grasp_rot, OPEN, FINE_SPEED if near else SPEED)
        return Move(self._way_out(tcp, local, grasp_rot, pre_grasp), grasp_rot, OPEN, SPEED)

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
