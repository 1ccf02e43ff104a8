"""Camera-pointing IK for both arms with mink: one Configuration, one QP per iteration."""

from __future__ import annotations

from collections.abc import Sequence

import mink
import mujoco
import numpy as np
from mink.limits.collision_avoidance_limit import compute_contact_normal_jacobian

from drift_envs import scene
from drift_envs.errors import InvalidArgumentError
from drift_envs.ik.backend import IKBackend
from drift_envs.ik.level_task import LevelTask
from drift_envs.ik.targets import IKTargets

# Joint speed limits: the xArm7's rated 180 deg/s for the arm joints; rails 0.6 m/s.
ARM_SPEED = np.pi
RAIL_SPEED = 0.6
# How far ahead along its way to the target the look-at point is taken (m): about one step of
# a fast (1 m/s) gripper.
LOOK_AHEAD = 0.02
RAIL_POSTURE_SHARE = 10.0
# Tikhonov damping of every QP (added to the Hessian's diagonal): near a singular arm (a
# stretched elbow, aligned wrist axes) millimetre errors otherwise ask for velocity-limited
# joint swings that flip sign every step.
DAMPING = 1e-4


def _subtree_geoms(model: mujoco.MjModel, body: str, colliding: bool = True) -> list[int]:
    ids = mink.get_subtree_geom_ids(model, model.body(body).id)
    if colliding:
        ids = [g for g in ids if model.geom_contype[g] or model.geom_conaffinity[g]]
    return ids


class _CollisionLimit(mink.CollisionAvoidanceLimit):
    """mink's collision avoidance, with its bound on the QP's displacement and a push back.

    For each geom pair closer than ``collision_detection_distance`` the normal displacement
    towards each other is bounded by ``gain * (d - d_min)``. Two differences to mink 1.3's own
    bound ``gain * (d - d_min) / dt`` (zero once ``d < d_min``): it is a displacement like the
    QP's other constraints (divided by a 20 ms dt it let one step close 40 times the gap), and
    below ``d_min`` it turns negative and pushes the pair apart, so the second-order creep of
    sliding contacts (closest points switching between boxes and capsules) cannot accumulate.
    Only pairs within range become QP rows. With ``push_back = False`` the bound is clipped
    at zero (never approach, never push): always feasible, the fallback when pushing apart
    and the other limits cannot all be met in one step.
    """

    push_back: bool = True

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float):
        del dt
        model, data = self.model, configuration.data
        if self.broadphase and self.max_num_contacts >= self.broadphase_min_pairs:
            indices = self._broadphase_survivors(data)
        else:
            indices = range(self.max_num_contacts)
        rows, bounds = [], []
        far = self.collision_detection_distance
        for idx in indices:
            geom1, geom2 = self.geom_id_pairs[idx]
            dist = mujoco.mj_geomDistance(model, data, geom1, geom2, far, self._fromto)
            if dist >= far - 1e-12:
                continue
            row = compute_contact_normal_jacobian(
                model, data, geom1, geom2, self._fromto, self._normal, self._jac1, self._jac2
            )
            rows.append(-row if dist >= 0 else row)  # the normal flips inside a penetration
            bound = self.gain * (dist - self.minimum_distance_from_collisions)
            bounds.append(bound if self.push_back else max(bound, 0.0))
        if not rows:
            return mink.Constraint()
        return mink.Constraint(G=np.array(rows), h=np.array(bounds))


class MinkIK(IKBackend):
    """Differential IK with mink over the whole robot model (two rails, two arms, fingers).

    Tasks, all in one QP: a frame task on the gripper TCP; on the camera a position task, a
    ``LookAtTask`` (optical axis through the look-at point) and a :class:`LevelTask` (image x
    axis horizontal), or a full frame task when an orientation is given; a small posture task.
    Limits: joint ranges, joint and rail speeds, and collision avoidance between the two arms
    and between each arm and the floor. QP solver: daqp.

    Args:
        model: the robot model (:func:`drift_envs.scene.build_robot_spec`, compiled).
        posture: preferred joint vector (16,) the posture task pulls towards.
        look_at_offset: the default look-at point, in the TCP frame (m).
        dt: control period (s); velocity limits bound each step to ``speed * dt``.
        iterations: QP solves per :meth:`solve` call (each over ``dt / iterations``).
        posture_cost: weight of the posture task on the arm joints, relative to the TCP
            position task. The rails get ten times that, so a carriage moves when the arm's
            reach needs it and otherwise stays put.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        posture: np.ndarray,
        *,
        look_at_offset: Sequence[float] = (0.0, 0.0, 0.0),
        dt: float = 0.02,
        iterations: int = 1,
        posture_cost: float = 1e-2,
    ):
        if not isinstance(model, mujoco.MjModel):
            raise InvalidArgumentError(
                f"model must be a mujoco.MjModel, got {type(model).__name__}"
            )
        posture = np.asarray(posture, dtype=float)
        if posture.shape != (len(scene.ROBOT_JOINTS),) or not np.all(np.isfinite(posture)):
            raise InvalidArgumentError(
                f"posture must be a finite ({len(scene.ROBOT_JOINTS)},) vector, "
                f"got shape {posture.shape}"
            )
        offset = np.asarray(look_at_offset, dtype=float)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise InvalidArgumentError(
                f"look_at_offset must be 3 finite numbers, got {look_at_offset!r}"
            )
        if not (dt > 0 and np.isfinite(dt)):
            raise InvalidArgumentError(f"dt must be positive, got {dt}")
        if not (isinstance(iterations, int) and iterations >= 1):
            raise InvalidArgumentError(f"iterations must be an int >= 1, got {iterations!r}")
        if not posture_cost >= 0:
            raise InvalidArgumentError(f"posture_cost must be >= 0, got {posture_cost}")

        self.model = model
        self.look_at_offset = offset
        self.dt = float(dt)
        self.iterations = iterations
        self.look_ahead = LOOK_AHEAD
        self.configuration = mink.Configuration(model)
        self._q_idx = scene.joint_qpos_indices(model, scene.ROBOT_JOINTS)
        self._finger_idx = scene.joint_qpos_indices(model, scene.FINGER_JOINTS)
        self._tcp_id = model.site(scene.TCP_SITE).id
        self.failures = 0  # QP solves that returned no solution (the step was skipped)

        self.tcp_task = mink.FrameTask(
            scene.TCP_SITE, "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1.0
        )
        self.camera_position_task = mink.FrameTask(
            scene.CAMERA_SITE, "site", position_cost=1.0, orientation_cost=0.0, lm_damping=1.0
        )
        self.look_at_task = mink.LookAtTask(
            scene.CAMERA_SITE, "site", axis=(0.0, 0.0, -1.0), cost=0.5, lm_damping=1.0
        )
        self.level_task = LevelTask(scene.CAMERA_SITE, "site", cost=0.5)
        self.camera_pose_task = mink.FrameTask(
            scene.CAMERA_SITE, "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1.0
        )
        cost = np.full(model.nv, posture_cost)
        rails = scene.joint_dof_indices(model, scene.ROBOT_JOINTS[:2])
        cost[rails] = RAIL_POSTURE_SHARE * posture_cost
        self.posture_task = mink.PostureTask(model, cost=cost)
        self.set_posture(posture)

        gripper_geoms = _subtree_geoms(model, scene.GRIPPER_ARM + "link2")
        camera_geoms = _subtree_geoms(model, scene.CAMERA_ARM + "link2")
        low_gripper = _subtree_geoms(model, scene.GRIPPER_ARM + "link4")
        low_camera = _subtree_geoms(model, scene.CAMERA_ARM + "link4")
        floor = [model.geom(scene.FLOOR_GEOM).id]
        self._collision_limits = [
            _CollisionLimit(
                model,
                [(gripper_geoms, camera_geoms)],
                minimum_distance_from_collisions=0.03,
                collision_detection_distance=0.1,
            ),
            _CollisionLimit(
                model,
                [(low_gripper + low_camera, floor)],
                minimum_distance_from_collisions=0.002,
                collision_detection_distance=0.05,
            ),
        ]
        self.limits: list[mink.Limit] = [
            mink.ConfigurationLimit(model, min_distance_from_limits=0.005),
            mink.VelocityLimit(
                model,
                {
                    name: (RAIL_SPEED if name.endswith("rail") else ARM_SPEED)
                    for name in scene.ROBOT_JOINTS
                },
            ),
            *self._collision_limits,
        ]
        self.reset(posture)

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
        """The default look-at point (world frame): ``look_at_offset`` in the TCP frame.

        With ``tcp_target`` the TCP is taken where this step will move it: towards the target
        by at most ``LOOK_AHEAD`` (the camera and gripper move in the same QP, so aiming at
        the TCP's start of step would leave the camera one step behind a moving gripper).
        """
        data = self.configuration.data
        tcp = data.site_xpos[self._tcp_id]
        if tcp_target is not None:
            ahead = np.asarray(tcp_target) - tcp
            dist = float(np.linalg.norm(ahead))
            tcp = tcp + (ahead if dist <= self.look_ahead else ahead * (self.look_ahead / dist))
        return tcp + data.site_xmat[self._tcp_id].reshape(3, 3) @ self.look_at_offset

    def solve(self, targets: IKTargets) -> np.ndarray:
        data = self.configuration.data
        data.qpos[self._finger_idx] = 0.5 * float(targets.opening)
        self.tcp_task.set_target(_se3(targets.tcp_rot, targets.tcp_pos))
        if targets.camera_rot is None:
            self.camera_position_task.set_target(_se3(np.eye(3), targets.camera_pos))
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
            velocity = self._solve_qp(tasks, dt)
            if velocity is None:
                self.failures += 1
                break
            self.configuration.integrate_inplace(velocity, dt)
        return self.q

    def _solve_qp(self, tasks: list, dt: float) -> np.ndarray | None:
        """One QP; if pushing colliding pairs apart is infeasible, retry without the push."""
        for push_back in (True, False):
            for limit in self._collision_limits:
                limit.push_back = push_back
            try:
                velocity = mink.solve_ik(
                    self.configuration, tasks, dt, "daqp", damping=DAMPING, limits=self.limits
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
