"""Scripted expert of the occluded task: pick and place's grasp machine, with a camera that
goes where its line of sight to the cube (and, while carrying, to the target) is clear, and a
gripper that crosses the wall above it.

Lines of sight are ray casts (``mujoco.mj_multiRay``) from candidate camera positions to
points of the cube and the target, against the whole scene as it is now (the wall, the
gripper arm and its hand, the camera arm's links) except the camera's own mount, which the
rays start in. Among the views that see the most, the choice prefers one that looks across
the fingers rather than along them (:func:`finger_alignment`): the hand closes around the
cube later, so a finger would stand in the way of a view along them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import mujoco
import numpy as np

from drift_envs import scene
from drift_envs.experts.base import SPEED
from drift_envs.experts.pick_place import CARRY_HEIGHT, PickPlaceExpert
from drift_envs.ik.collisions import obstacle_geoms
from drift_envs.tasks.pick_place import CUBE_HALF

if TYPE_CHECKING:
    from drift_envs.mvs_env import MVSEnv
    from drift_envs.tasks.occluded import OccludedTask

# Candidate camera positions: a grid over the camera arm's comfortable reach on the robot's
# +x side (the camera rail is at x = 0.9), inside the reduced action's camera bounds.
CANDIDATE_X = (0.65, 0.75, 0.85)
CANDIDATE_Y = tuple(np.round(np.arange(-0.40, 0.51, 0.1), 2))
CANDIDATE_Z = (0.45, 0.55, 0.65)
# The camera moves twice as fast as the TCP (0.5 m/s, within the rails' 0.6 m/s): the cube is
# in view after about 30 steps instead of 60.
CAMERA_SPEED = 2 * SPEED
# Preferred distance from the camera to the cube (m): the 0.05 m cube is about 8 pixels
# across at 96 x 96, and the TCP above the cube stays in the image with it.
VIEW_DISTANCE = 0.55
# Weights of the choice among the clear candidates (per metre; alignment is in [0, 1]).
ALIGNMENT_WEIGHT = 0.5
DISTANCE_WEIGHT = 1.0
# The camera choice is made again when the cube has moved this far since the last one (m),
# or when the chosen view sees less than this share of the points (a little less than all
# keeps the camera from hopping each time a finger or a link passes one ray).
RECHOOSE_DISTANCE = 0.02
KEEP_FRACTION = 0.7
# The TCP crosses an obstacle this far above its top (m): the pads reach 0.02 m below the TCP
# and the IK keeps 0.03 m from the obstacle.
CLEARANCE = 0.07
# The hand's footprint for the crossing test (m): offsets from the TCP of the rays along the
# way (below the pads, and on both sides at the housing's half width).
HAND_OFFSETS = np.array(
    [[0.0, 0.0, -0.03], [0.06, 0.0, -0.03], [-0.06, 0.0, -0.03], [0.0, 0.06, -0.03],
     [0.0, -0.06, -0.03]]
)  # fmt: skip


def _obstacle_mask() -> np.ndarray:
    mask = np.zeros(6, dtype=np.uint8)
    mask[scene.OBSTACLE_GROUP] = 1
    return mask


def finger_alignment(camera: np.ndarray, cube: np.ndarray, yaw: float) -> float:
    """How much the camera looks along the finger axis at the cube, in [0, 1]: |sin| of the
    horizontal angle between the camera's bearing and the gripper's x axis (turned by the
    cube's yaw). 0: the camera looks across the fingers, the cube shows between them; 1: a
    finger stands between the camera and the cube."""
    bearing = np.arctan2(camera[1] - cube[1], camera[0] - cube[0])
    return float(abs(np.sin(bearing - yaw)))


class OccludedExpert(PickPlaceExpert):
    """Pick and place round an obstacle: the camera goes where it sees what the gripper needs.

    The grasp machine is :class:`PickPlaceExpert`'s. Added: :meth:`_camera_goal` picks, among
    candidate camera positions, one whose rays reach the most of the cube's points (and,
    holding the cube, the target's) past the wall and the arms, preferring a view across the
    fingers, the :data:`VIEW_DISTANCE` and little travel; the hover and carry heights rise
    above an obstacle when the straight way to them crosses it. Like the other experts it
    reads the simulator at every call and acts from any state.
    """

    task: OccludedTask
    #: Where the camera heads when no candidate sees the cube (above the cube's start region).
    camera_goal: ClassVar[np.ndarray] = np.array([0.75, 0.15, 0.65])
    camera_speed: ClassVar[float] = CAMERA_SPEED

    def __init__(self, env: MVSEnv):
        self._mask = _obstacle_mask()
        self._candidates = np.array(
            [(x, y, z) for x in CANDIDATE_X for y in CANDIDATE_Y for z in CANDIDATE_Z]
        )
        model = env.model
        self._obstacles = np.array(obstacle_geoms(model), dtype=int)  # what the IK avoids
        # The rays start at the optical centre, on the face of the camera's own body.
        self._mount = int(model.site_bodyid[model.site(scene.CAMERA_SITE).id])
        super().__init__(env)
        # What a ray may hit on its way to a point and still count as seeing it.
        names = (*self.task.object_geoms, *self.task.target_geoms)
        self._seen = np.array([model.geom(name).id for name in names], dtype=np.int32)

    def reset(self) -> None:
        super().reset()
        self._view: np.ndarray | None = None  # the chosen camera position
        self._view_cube: np.ndarray | None = None  # the cube's position when it was chosen
        self._view_holding = False

    # -------------------------------------------------------------------- line of sight

    def sight_points(self, holding: bool) -> np.ndarray:
        """Points the camera must see: the cube's centre and its corners pulled 20 % in
        (so a ray that grazes an edge does not count), and while holding the target's
        centre and rim."""
        data = self.env.data
        cube = self.task.cube_pos(data)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, self.task.cube_quat(data))
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        points = [cube, *(cube + 0.8 * CUBE_HALF * rot.reshape(3, 3) @ c for c in corners)]
        if holding:
            target = self.task.target_pos - np.array([0.0, 0.0, CUBE_HALF])
            rim = [target + 0.02 * np.array([np.cos(a), np.sin(a), 0.0]) for a in (0, 2.1, 4.2)]
            points += [target, *rim]
        return np.array(points)

    def clear_fraction(self, camera: np.ndarray, points: np.ndarray) -> float:
        """The share of the rays from ``camera`` to ``points`` that reach them or the cube or
        target they lie on, rather than something in front (the camera's mount excluded)."""
        vec = points - camera
        dist_to = np.linalg.norm(vec, axis=1)
        vec = (vec / dist_to[:, None]).ravel()
        n = len(points)
        geomid = np.zeros(n, dtype=np.int32)
        dist = np.zeros(n)
        mujoco.mj_multiRay(
            self.env.model, self.env.data, camera, vec, None, 1, self._mount, geomid, dist,
            None, n, mujoco.mjMAXVAL,
        )  # fmt: skip
        seen = (geomid < 0) | (dist >= dist_to - 1e-4) | np.isin(geomid, self._seen)
        return float(seen.mean())

    def choose_view(self, holding: bool) -> np.ndarray:
        """The candidate camera position that sees the most of :meth:`sight_points`; among
        equals, the cheapest in finger alignment, distance from :data:`VIEW_DISTANCE` and
        travel from the camera's commanded position."""
        points = self.sight_points(holding)
        cube = points[0]
        _, yaw = self._cube()
        current = self._camera if self._camera is not None else self.env.camera_pose()[0]
        clear = np.array([self.clear_fraction(c, points) for c in self._candidates])
        best = clear >= clear.max() - 1e-9
        if clear.max() <= 0.0:
            return self.camera_goal.copy()
        candidates = self._candidates[best]
        cost = (
            ALIGNMENT_WEIGHT * np.array([finger_alignment(c, cube, yaw) for c in candidates])
            + DISTANCE_WEIGHT * np.abs(np.linalg.norm(candidates - cube, axis=1) - VIEW_DISTANCE)
            + np.linalg.norm(candidates - current, axis=1)
        )
        return candidates[int(np.argmin(cost))].copy()

    def _camera_goal(self) -> np.ndarray:
        """The chosen view, chosen again when the cube moved, the phase changed or the view
        stopped being clear."""
        holding = self.holding()
        cube = self.task.cube_pos(self.env.data)
        if (
            self._view is None
            or self._view_cube is None
            or holding != self._view_holding
            or np.linalg.norm(cube - self._view_cube) > RECHOOSE_DISTANCE
            or self.clear_fraction(self._view, self.sight_points(holding)) < KEEP_FRACTION
        ):
            self._view = self.choose_view(holding)
            self._view_cube = cube
            self._view_holding = holding
        return self._view

    # ----------------------------------------------------------------- over the wall

    def path_blocked(self, start: np.ndarray, end: np.ndarray) -> bool:
        """Whether the hand moved straight from ``start`` to ``end`` (TCP positions) would
        cross an obstacle: rays along the way from the hand's footprint."""
        step = np.asarray(end, dtype=float) - start
        length = float(np.linalg.norm(step))
        if length < 1e-6:
            return False
        direction = step / length
        geomid = np.zeros(1, dtype=np.int32)
        for offset in HAND_OFFSETS:
            hit = mujoco.mj_ray(
                self.env.model, self.env.data, start + offset, direction, self._mask, 1, -1,
                geomid,
            )  # fmt: skip
            if 0.0 <= hit < length:
                return True
        return False

    def clear_height(self) -> float:
        """TCP height that passes over every obstacle: the highest top plus
        :data:`CLEARANCE`."""
        model, data = self.env.model, self.env.data
        tops = [
            data.geom_xpos[g][2]
            + np.abs(data.geom_xmat[g].reshape(3, 3)[2]) @ model.geom_aabb[g][3:]
            for g in self._obstacles
        ]
        return float(max(tops, default=0.0)) + CLEARANCE

    def _hover(self, cube: np.ndarray) -> np.ndarray:
        """Pick and place's hover point, raised above the obstacles when the way there from
        the TCP crosses one."""
        hover = super()._hover(cube)
        tcp, _ = self.env.tcp_pose()
        if self.path_blocked(tcp, hover):
            hover[2] = max(hover[2], self.clear_height())
        return hover

    def _carry_height(self, cube: np.ndarray) -> float:
        """Pick and place's carry height, raised when the way to the target crosses an
        obstacle (the cube hangs :data:`CUBE_HALF` below its centre)."""
        carry = super()._carry_height(cube)
        start = np.array([cube[0], cube[1], carry])
        end = np.array([*self.task.target_pos[:2], carry])
        if self.path_blocked(start, end):
            return max(carry, self.clear_height() - 0.01)
        return carry

    def _sideways_from(self, carry: float) -> float:
        """Move towards the target only once the cube is near the carry height when that
        was raised for an obstacle."""
        default = super()._sideways_from(carry)
        return max(default, carry - 0.05) if carry > CARRY_HEIGHT else default
