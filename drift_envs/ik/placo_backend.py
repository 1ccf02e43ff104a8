"""Camera-pointing IK for both arms with placo: the mink backend's QP, built from placo tasks.

Needs the optional extra ``placo`` (placo and pin 3.8.0): ``pip install "drift-mvs[placo]"``.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import mujoco
import numpy as np

from drift_envs import scene
from drift_envs.errors import InvalidArgumentError, MissingDependencyError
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
from drift_envs.ik.image_roll import image_roll
from drift_envs.ik.pinocchio_mjcf import pinocchio_geometry_names, pinocchio_mjcf, plane_geoms
from drift_envs.ik.targets import IKTargets
from drift_envs.rotations import WORLD_UP, cross3

try:
    import coal  # placo's collision library, installed with it
    import pinocchio
    import placo
except ImportError as exc:  # the optional extra is not installed (the cause is chained)
    raise MissingDependencyError(
        'ik_backend="placo" needs the placo IK solver (the packages placo and pin 3.8.0), '
        'which is not installed (the default ik_backend="mink" needs nothing more). '
        'Install it with: pip install "drift-mvs[placo]"'
    ) from exc

CAMERA_AXIS = np.array([0.0, 0.0, -1.0])  # a MuJoCo camera looks along its -z axis
FINGER_SPEED = 1.0  # m/s; the fingers are masked out of the QP, any finite bound will do
# When pushing colliding pairs apart and the other limits cannot all be met in one step, the
# collision rows become soft with this weight for that step.
SOFT_COLLISION_WEIGHT = 1e3


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence the C++ side's "Loading model" line (written to the process's stdout, file
    descriptor 1); without a usable descriptor 1 there is nothing to silence."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def load_robot(model: mujoco.MjModel) -> placo.RobotWrapper:
    """A placo robot of ``model`` (:func:`drift_envs.ik.pinocchio_mjcf.pinocchio_mjcf`), with
    no collision pairs yet."""
    with tempfile.TemporaryDirectory(prefix="drift_placo_") as folder:
        path = Path(folder) / "robot.xml"
        path.write_text(pinocchio_mjcf(model))
        with _quiet_stdout():
            return placo.RobotWrapper(str(path), placo.Flags.mjcf | placo.Flags.ignore_collisions)


def _log6(rot: np.ndarray, pos: np.ndarray, rot_target: np.ndarray, pos_target: np.ndarray):
    """mink's frame-task error, the body twist log(T^-1 T_target), as (linear, angular)."""
    twist = pinocchio.log6(pinocchio.SE3(rot, pos).actInv(pinocchio.SE3(rot_target, pos_target)))
    return twist.linear, twist.angular


def _affine(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = rot
    transform[:3, 3] = pos
    return transform


class PlacoIK(IKBackend):
    """Differential IK with placo over the whole robot (two rails, two arms; fingers fixed).

    The same weighted least squares as :class:`drift_envs.ik.mink_backend.MinkIK`, one QP
    per control step (placo's own solver), with placo's tasks:

    - the gripper TCP: a frame task;
    - the camera: a position task; the look-at (placo has no look-at task) is an axis-align
      task on the optical axis whose target axis is set before every QP to the direction
      from the camera to the look-at point; the level image is an orientation task towards
      the current camera frame rolled level, masked (in a custom frame) to the one row of
      :func:`drift_envs.ik.image_roll.image_roll`: the image roll and its gradient. With a
      full camera orientation (``"ee"`` space) an orientation task replaces both;
    - a posture task per group (arm joints, rails ten times heavier);
    - joint ranges (hard), joint and rail speeds (hard), and placo's collision-avoidance
      constraint (pinocchio/coal distances on the same primitive geoms as MuJoCo's) between
      the two arms and between each arm and the floor or a task's static obstacles (these
      keep the arms' own 0.03 m, placo's one margin).

    Weights are mink's costs squared (placo weighs squared residuals, mink the residuals),
    mink's Levenberg-Marquardt damping of the TCP, camera and look-at tasks is added to the
    QP's regularisation, and its Tikhonov damping likewise.

    The robot model is written from the compiled MuJoCo model
    (:func:`drift_envs.ik.pinocchio_mjcf.pinocchio_mjcf`). placo has one collision margin
    for all pairs; the arms keep 0.03 m from each other and 0.002 m from the floor, so the
    floor is the half-space below z = -(0.03 - 0.002) in placo's collision model: an exact
    rewrite, the distance to a half-space shifts by its offset.

    Args: those of :class:`IKBackend`.
    """

    def _build(self, posture: np.ndarray) -> None:
        model = self.model
        self.robot = load_robot(model)
        robot = self.robot
        self._q_idx = np.array([robot.get_joint_offset(n) for n in scene.ROBOT_JOINTS])
        self._finger_idx = np.array([robot.get_joint_offset(n) for n in scene.FINGER_JOINTS])
        for name, (low, high) in zip(
            scene.ROBOT_JOINTS, scene.joint_ranges(model, scene.ROBOT_JOINTS), strict=True
        ):
            if model.jnt_limited[model.joint(name).id]:
                robot.set_joint_limits(name, low + JOINT_LIMIT_MARGIN, high - JOINT_LIMIT_MARGIN)
        for name, speed in joint_speeds().items():
            robot.set_velocity_limit(name, speed)

        solver = placo.KinematicsSolver(robot)
        self.solver = solver
        solver.mask_fbase(True)
        for name in scene.FINGER_JOINTS:
            robot.set_velocity_limit(name, FINGER_SPEED)
            solver.mask_dof(name)
        solver.dt = self.dt / self.iterations
        solver.enable_joint_limits(True)
        solver.enable_velocity_limits(True)

        self.tcp_task = solver.add_frame_task(scene.TCP_SITE, np.eye(4))
        self.tcp_task.configure("tcp", "soft", 1.0, TCP_ORIENTATION_COST**2)
        self.camera_position_task = solver.add_position_task(scene.CAMERA_SITE, np.zeros(3))
        self.camera_position_task.configure("camera_position", "soft", 1.0)
        self.look_at_task = solver.add_axisalign_task(scene.CAMERA_SITE, CAMERA_AXIS, CAMERA_AXIS)
        self.level_task = solver.add_orientation_task(scene.CAMERA_SITE, np.eye(3))
        self.level_task.mask.set_axises("x", "custom")
        self.camera_orientation_task = solver.add_orientation_task(scene.CAMERA_SITE, np.eye(3))
        self.arm_posture_task = solver.add_joints_task()
        self.arm_posture_task.configure("arm_posture", "soft", self.posture_cost**2)
        self.rail_posture_task = solver.add_joints_task()
        self.rail_posture_task.configure(
            "rail_posture", "soft", (RAIL_POSTURE_SHARE * self.posture_cost) ** 2
        )
        self.set_posture(posture)

        self.collision_pairs = self._add_collision_pairs(model)
        self.collision_constraint = solver.add_avoid_self_collisions_constraint()
        arms, _ = collision_groups(model)
        self.collision_constraint.self_collisions_margin = arms.minimum_distance
        self.collision_constraint.self_collisions_trigger = arms.detection_distance
        self._harden_collisions(True)
        self.reset(posture)

    # -------------------------------------------------------------------------- set-up

    def _add_collision_pairs(self, model: mujoco.MjModel) -> int:
        """Put the collision groups' pairs into placo's collision model; return their count.

        The floor (a MuJoCo plane, which pinocchio's MJCF parser skips) becomes a coal
        half-space, lowered so that the arms' margin leaves the floor group's gap.
        """
        collision_model = self.robot.collision_model
        collision_model.removeAllCollisionPairs()
        names = pinocchio_geometry_names(model)
        arms, floor = collision_groups(model)
        shift = arms.minimum_distance - floor.minimum_distance
        for plane in plane_geoms(model):
            if model.geom_bodyid[plane] != 0:
                raise InvalidArgumentError(
                    f"plane geom {plane} is not fixed to the world: pinocchio has no planes"
                )
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, model.geom_quat[plane])
            normal = rot.reshape(3, 3)[:, 2]
            offset = float(normal @ model.geom_pos[plane]) - shift
            halfspace = coal.Halfspace(normal, offset)
            names[plane] = model.geom(plane).name or f"plane{plane}"
            collision_model.addGeometryObject(
                pinocchio.GeometryObject(names[plane], 0, 0, pinocchio.SE3.Identity(), halfspace)
            )
        count = 0
        for group in (arms, floor, *obstacle_groups(model)):
            for a, b in group_pairs(model, group):
                collision_model.addCollisionPair(
                    pinocchio.CollisionPair(
                        collision_model.getGeometryId(names[a]),
                        collision_model.getGeometryId(names[b]),
                    )
                )
                count += 1
        return count

    def _harden_collisions(self, hard: bool) -> None:
        if hard:
            self.collision_constraint.configure("collisions", "hard", 1.0)
        else:
            self.collision_constraint.configure("collisions", "soft", SOFT_COLLISION_WEIGHT)

    # ------------------------------------------------------------------------ interface

    def set_posture(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=float)
        joints = dict(zip(scene.ROBOT_JOINTS, q.tolist(), strict=True))
        self.arm_posture_task.set_joints({n: v for n, v in joints.items() if "rail" not in n})
        self.rail_posture_task.set_joints({n: v for n, v in joints.items() if "rail" in n})

    def reset(self, q: np.ndarray) -> None:
        self.robot.state.q[self._q_idx] = np.asarray(q, dtype=float)
        self.robot.update_kinematics()

    @property
    def q(self) -> np.ndarray:
        return self.robot.state.q[self._q_idx].copy()

    def frame_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and rotation (3, 3) of a site of the solution (world frame)."""
        transform = self.robot.get_T_world_frame(name)
        return transform[:3, 3].copy(), transform[:3, :3].copy()

    def look_at_point(self, tcp_target: np.ndarray | None = None) -> np.ndarray:
        """The default look-at point (world frame), as :meth:`MinkIK.look_at_point`."""
        pos, rot = self.frame_pose(scene.TCP_SITE)
        return self._look_at_from(pos, rot, tcp_target)

    def solve(self, targets: IKTargets) -> np.ndarray:
        robot = self.robot
        robot.state.q[self._finger_idx] = 0.5 * float(targets.opening)
        tcp_rot = np.asarray(targets.tcp_rot, dtype=float)
        tcp_pos = np.asarray(targets.tcp_pos, dtype=float)
        camera_pos = np.asarray(targets.camera_pos, dtype=float)
        self.tcp_task.T_world_frame = _affine(tcp_rot, tcp_pos)
        self.camera_position_task.target_world = camera_pos
        pointing = targets.camera_rot is None
        if not pointing:
            self.camera_orientation_task.R_world_frame = np.asarray(targets.camera_rot, float)
        self.camera_orientation_task.configure(
            "camera_orientation", "soft", 0.0 if pointing else CAMERA_ORIENTATION_COST**2
        )
        for _ in range(self.iterations):
            robot.update_kinematics()
            mu = self._lm_damping(targets, tcp_pos, tcp_rot, camera_pos)
            if pointing:
                point = self.look_at_point(tcp_pos) if targets.look_at is None else targets.look_at
                mu += self._point_camera(np.asarray(point, dtype=float))
            else:
                self.look_at_task.configure("look_at", "soft", 0.0)
                self.level_task.configure("level", "soft", 0.0)
            self.solver.problem.regularization = DAMPING + mu
            if not self._solve_qp():
                self.failures += 1
                break
        robot.update_kinematics()
        return self.q

    # --------------------------------------------------------------------------- inside

    def _lm_damping(
        self,
        targets: IKTargets,
        tcp_pos: np.ndarray,
        tcp_rot: np.ndarray,
        camera_pos: np.ndarray,
    ) -> float:
        """mink's Levenberg-Marquardt terms of the TCP and camera frame tasks."""
        pos, rot = self.frame_pose(scene.TCP_SITE)
        linear, angular = _log6(rot, pos, tcp_rot, tcp_pos)
        mu = linear @ linear + TCP_ORIENTATION_COST**2 * (angular @ angular)
        pos, rot = self.frame_pose(scene.CAMERA_SITE)
        if targets.camera_rot is None:  # a position task: the target keeps the rotation
            linear, _ = _log6(rot, pos, rot, camera_pos)
            mu += linear @ linear
        else:
            linear, angular = _log6(rot, pos, np.asarray(targets.camera_rot, float), camera_pos)
            mu += linear @ linear + CAMERA_ORIENTATION_COST**2 * (angular @ angular)
        return LM_DAMPING * float(mu)

    def _point_camera(self, point: np.ndarray) -> float:
        """Aim the look-at task at ``point`` and roll the level task's target level; return
        the look-at task's Levenberg-Marquardt term (as mink's ``LookAtTask``)."""
        pos, rot = self.frame_pose(scene.CAMERA_SITE)
        direction = point - pos
        distance = float(np.linalg.norm(direction))
        mu = 0.0
        if distance > 1e-9:
            self.look_at_task.targetAxis_world = direction / distance
            self.look_at_task.configure("look_at", "soft", LOOK_AT_COST**2)
            error = CAMERA_AXIS - rot.T @ direction / distance
            mu = LM_DAMPING * LOOK_AT_COST**2 * float(error @ error)
        else:  # the camera sits on the point: no direction to look in
            self.look_at_task.configure("look_at", "soft", 0.0)
        self._roll_level(rot)
        return mu

    def _roll_level(self, rot: np.ndarray) -> None:
        """Set the level task to the image roll and its gradient
        (:func:`drift_envs.ik.image_roll.image_roll`, as mink's
        :class:`drift_envs.ik.mink_level_task.LevelTask`).

        The task is placo's orientation task towards the current camera frame rolled level
        (so its error is the roll, about the optical axis), masked to one row in a custom
        frame: the row ``g`` with ``g . J_w`` the roll's derivative. As ``g . z = 1``, the
        row's error is the roll itself. Off when the roll is undefined.
        """
        roll = image_roll(rot)
        if roll is None:
            self.level_task.configure("level", "soft", 0.0)
            return
        z_axis = rot[:, 2]
        right = cross3(-z_axis, WORLD_UP)
        right /= np.linalg.norm(right)
        self.level_task.R_world_frame = np.column_stack([right, cross3(z_axis, right), z_axis])
        gradient = np.zeros((3, 3))
        gradient[0] = roll[1]
        self.level_task.mask.R_custom_world = gradient
        self.level_task.configure("level", "soft", LEVEL_COST**2)

    def _solve_qp(self) -> bool:
        """One QP, applied; if pushing colliding pairs apart is infeasible, retry with the
        collision rows soft. False when no step could be taken."""
        state = self.robot.state
        q_before = state.q.copy()
        for hard in (True, False):
            self._harden_collisions(hard)
            try:
                step = self.solver.solve(True)
            except RuntimeError:
                continue
            finally:
                self._harden_collisions(True)
            if np.all(np.isfinite(step)) and np.all(np.isfinite(state.q)):
                return True
            state.q[:] = q_before
        return False
