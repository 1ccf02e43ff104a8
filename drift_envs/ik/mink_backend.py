"""Camera-pointing IK for both arms with mink: one Configuration, one QP per iteration."""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from drift_envs import scene
from drift_envs.ik.backend import (
    CAMERA_ORIENTATION_COST,
    DAMPING,
    JOINT_LIMIT_MARGIN,
    LEVEL_COST,
    LM_DAMPING,
    LOOK_AT_COST,
    RAIL_POSTURE_SHARE,
    TCP_ORIENTATION_COST,
    IKBackend,
    joint_speeds,
)
from drift_envs.ik.collisions import collision_groups, group_pairs, obstacle_groups
from drift_envs.ik.mink_collision_limit import CollisionLimit
from drift_envs.ik.mink_level_task import LevelTask
from drift_envs.ik.targets import IKTargets


class MinkIK(IKBackend):
    """Differential IK with mink over the whole robot model (two rails, two arms, fingers).

    Tasks, all in one QP: a frame task on the gripper TCP; on the camera a position task (a
    frame task whose target keeps the current rotation, so its error is the position alone), a
    ``LookAtTask`` (optical axis through the look-at point) and a :class:`LevelTask` (image x
    axis horizontal), or a full frame task when an orientation is given; a small posture task.
    Limits: joint ranges, joint and rail speeds, and collision avoidance
    (:class:`drift_envs.ik.mink_collision_limit.CollisionLimit`) between the two arms and
    between each arm and the floor or a task's static obstacles. The fingers are set from the
    opening and frozen in the QP. QP solver: daqp.

    Args: those of :class:`IKBackend`.
    """

    def _build(self, posture: np.ndarray) -> None:
        model = self.model
        self.configuration = mink.Configuration(model)
        self._q_idx = scene.joint_qpos_indices(model, scene.ROBOT_JOINTS)
        self._finger_idx = scene.joint_qpos_indices(model, scene.FINGER_JOINTS)
        # The fingers are set from the opening, never solved for: frozen in the QP, or the
        # collision limits could be met by moving fingers that then snap back.
        self._freeze_fingers = mink.DofFreezingTask(
            model, dof_indices=scene.joint_dof_indices(model, scene.FINGER_JOINTS).tolist()
        )
        self._tcp_id = model.site(scene.TCP_SITE).id
        self._camera_id = model.site(scene.CAMERA_SITE).id
        self._build_tasks(posture)
        self._build_limits()
        self.reset(posture)

    def _build_tasks(self, posture: np.ndarray) -> None:
        """The frame, look-at, level and posture tasks (see the class docstring)."""
        model, posture_cost = self.model, self.posture_cost
        self.tcp_task = mink.FrameTask(
            scene.TCP_SITE,
            "site",
            position_cost=1.0,
            orientation_cost=TCP_ORIENTATION_COST,
            lm_damping=LM_DAMPING,
        )
        self.camera_position_task = mink.FrameTask(
            scene.CAMERA_SITE,
            "site",
            position_cost=1.0,
            orientation_cost=0.0,
            lm_damping=LM_DAMPING,
        )
        self.look_at_task = mink.LookAtTask(
            scene.CAMERA_SITE,
            "site",
            axis=(0.0, 0.0, -1.0),
            cost=LOOK_AT_COST,
            lm_damping=LM_DAMPING,
        )
        self.level_task = LevelTask(scene.CAMERA_SITE, "site", cost=LEVEL_COST)
        self.camera_pose_task = mink.FrameTask(
            scene.CAMERA_SITE,
            "site",
            position_cost=1.0,
            orientation_cost=CAMERA_ORIENTATION_COST,
            lm_damping=LM_DAMPING,
        )
        cost = np.full(model.nv, posture_cost)
        rails = scene.joint_dof_indices(model, scene.ROBOT_JOINTS[:2])
        cost[rails] = RAIL_POSTURE_SHARE * posture_cost
        self.posture_task = mink.PostureTask(model, cost=cost)
        self.set_posture(posture)

    def _build_limits(self) -> None:
        """Joint ranges (the fingers exempt), joint and rail speeds, collision avoidance."""
        model = self.model
        self._collision_limits = [
            CollisionLimit(
                model,
                group_pairs(model, group),
                minimum_distance=group.minimum_distance,
                detection_distance=group.detection_distance,
            )
            for group in (*collision_groups(model), *obstacle_groups(model))
        ]
        joint_limit = mink.ConfigurationLimit(model, min_distance_from_limits=JOINT_LIMIT_MARGIN)
        # Frozen fingers sit anywhere in their range, the margin included (open = at the end).
        joint_limit.lower[self._finger_idx] = -mujoco.mjMAXVAL
        joint_limit.upper[self._finger_idx] = mujoco.mjMAXVAL
        self.limits: list[mink.Limit] = [
            joint_limit,
            mink.VelocityLimit(model, joint_speeds()),
            *self._collision_limits,
        ]

    def set_posture(self, q: np.ndarray) -> None:
        full = self.configuration.q
        full[self._q_idx] = q
        self.posture_task.set_target(full)

    def reset(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=float)
        full = self.configuration.q
        full[self._q_idx] = q
        self.configuration.update(full)

    @property
    def q(self) -> np.ndarray:
        return self.configuration.data.qpos[self._q_idx].copy()

    def look_at_point(self, tcp_target: np.ndarray | None = None) -> np.ndarray:
        """The default look-at point (world frame): ``look_at_offset`` in the TCP frame,
        with the TCP taken where this step moves it when ``tcp_target`` is given."""
        data = self.configuration.data
        rot = data.site_xmat[self._tcp_id].reshape(3, 3)
        return self._look_at_from(data.site_xpos[self._tcp_id], rot, tcp_target)

    def solve(self, targets: IKTargets) -> np.ndarray:
        data = self.configuration.data
        data.qpos[self._finger_idx] = 0.5 * float(targets.opening)
        self.tcp_task.set_target(_se3(targets.tcp_rot, targets.tcp_pos))
        if targets.camera_rot is None:
            tasks = [
                self.tcp_task,
                self.camera_position_task,
                self.look_at_task,
                self.level_task,
                self.posture_task,
            ]
        else:
            self.camera_pose_task.set_target(_se3(targets.camera_rot, targets.camera_pos))
            tasks = [self.tcp_task, self.camera_pose_task, self.posture_task]
        dt = self.dt / self.iterations
        for _ in range(self.iterations):
            if targets.camera_rot is None:
                point = (
                    self.look_at_point(targets.tcp_pos)
                    if targets.look_at is None
                    else targets.look_at
                )
                self.look_at_task.set_target(point)
                self.camera_position_task.set_target(
                    _se3(self._camera_rotation(), targets.camera_pos)
                )
            velocity = self._solve_qp(tasks, dt)
            if velocity is None:
                self.failures += 1
                break
            self.configuration.integrate_inplace(velocity, dt)
        return self.q

    def _camera_rotation(self) -> np.ndarray:
        return self.configuration.data.site_xmat[self._camera_id].reshape(3, 3).copy()

    def _solve_qp(self, tasks: list, dt: float) -> np.ndarray | None:
        """One QP; if pushing colliding pairs apart is infeasible, retry without the push."""
        for push_back in (True, False):
            for limit in self._collision_limits:
                limit.push_back = push_back
            try:
                velocity = mink.solve_ik(
                    self.configuration,
                    tasks,
                    dt,
                    "daqp",
                    damping=DAMPING,
                    limits=self.limits,
                    constraints=[self._freeze_fingers],
                )
            except mink.NoSolutionFound:
                continue
            if np.all(np.isfinite(velocity)):
                return velocity
        return None


def _se3(rot: np.ndarray, pos: np.ndarray) -> mink.SE3:
    return mink.SE3.from_rotation_and_translation(
        mink.SO3.from_matrix(np.asarray(rot, dtype=float)), np.asarray(pos, dtype=float)
    )
