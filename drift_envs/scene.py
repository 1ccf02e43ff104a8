"""Build the MuJoCo scene: the room, two rails with one xArm7 each, and a task's content.

Both arms come from the same ``xarm7.xml``, loaded once per arm and attached with
``MjSpec.attach`` under the name prefixes ``gripper_arm/`` and ``camera_arm/``. The gripper arm
carries ``gripper.xml`` and the camera arm ``camera_mount.xml`` on their flange sites.

Each task has a scene file that includes ``scene.xml`` (the room) and adds its furniture and
objects. Two models are compiled from it: the *simulation model*, and the *robot model* that
the inverse kinematics works on, the same spec without the task's movable objects.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from drift_envs.assets import asset_path
from drift_envs.errors import InvalidArgumentError

GRIPPER_ARM = "gripper_arm/"
CAMERA_ARM = "camera_arm/"
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))

# The robot's joint vector everywhere in drift_envs (the joint action space, the IK output,
# the servo targets): both rails, then the gripper arm's seven joints, then the camera arm's.
ROBOT_JOINTS: tuple[str, ...] = (
    GRIPPER_ARM + "rail",
    CAMERA_ARM + "rail",
    *(GRIPPER_ARM + j for j in ARM_JOINTS),
    *(CAMERA_ARM + j for j in ARM_JOINTS),
)
FINGER_JOINTS = (GRIPPER_ARM + "left_finger", GRIPPER_ARM + "right_finger")
TCP_SITE = GRIPPER_ARM + "tcp"
CAMERA_SITE = CAMERA_ARM + "optics"
CAMERA_NAME = "viewpoint"
OVERVIEW_CAMERA = "overview"
GRIPPER_BASE = GRIPPER_ARM + "link_base"
CAMERA_BASE = CAMERA_ARM + "link_base"
PAD_GEOMS = (GRIPPER_ARM + "left_pad", GRIPPER_ARM + "right_pad")
FLOOR_GEOM = "floor"
OPENING_RANGE = (0.0, 0.085)  # metres between the finger pads
ELBOW_IK_MAX = 2.69  # rad: joint4 just short of the stretched arm (2.742), see robot_spec

# Geom group of a task's static obstacles (walls, shelves): the IK keeps the arms clear of
# them (drift_envs.ik.collisions.obstacle_groups) and the experts' line-of-sight rays test
# them. Group 2 is drawn by default, so they show in every image.
OBSTACLE_GROUP = 2

# Collision bits (contype / conaffinity): world 1, gripper arm 2, camera arm 4, objects 8.
WORLD_BIT, GRIPPER_BIT, CAMERA_BIT, OBJECT_BIT = 1, 2, 4, 8


@dataclass(frozen=True)
class RailPlacement:
    """Where the rails stand. Both rails run along world y.

    Attributes:
        gripper_rail_x: x of the gripper arm's rail (m).
        camera_rail_x: x of the camera arm's rail (m); the arm is turned to face -x.
        rail_height: height of the rails' base (m): 0 on the floor, or a counter's height.
    """

    gripper_rail_x: float = 0.0
    camera_rail_x: float = 0.9
    rail_height: float = 0.0


def _yaw_quat(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _set_collision_bits(body: mujoco.MjsBody, own: int, other_arm: int) -> None:
    """Give every colliding geom under ``body`` its arm's bit; collide with world, objects and
    the other arm, never with its own arm (the links' capsules overlap at the joints)."""
    for geom in body.find_all(mujoco.mjtObj.mjOBJ_GEOM):
        if geom.contype or geom.conaffinity:
            geom.contype = own
            geom.conaffinity = WORLD_BIT | OBJECT_BIT | other_arm


def _add_arm(
    spec: mujoco.MjSpec, role: str, tool_file: str, pos: list[float], yaw: float, bits: tuple
) -> None:
    """Rail at ``pos`` turned by ``yaw``, the arm on its carriage, the tool on its flange; all
    three under the prefix ``role``."""
    frame = spec.worldbody.add_frame(pos=pos, quat=_yaw_quat(yaw))
    spec.attach(mujoco.MjSpec.from_file(str(asset_path("rail.xml"))), frame=frame, prefix=role)
    arm = mujoco.MjSpec.from_file(str(asset_path("xarm7.xml")))
    spec.attach(arm, site=spec.site(role + "mount"), prefix=role)
    tool = mujoco.MjSpec.from_file(str(asset_path(tool_file)))
    spec.attach(tool, site=spec.site(role + "flange"), prefix=role)
    _set_collision_bits(spec.body(role + "link_base"), *bits)


def build_spec(scene_file: str, rails: RailPlacement = RailPlacement()) -> mujoco.MjSpec:
    """A task's scene file (which includes ``scene.xml``, the room) with both rails and arms."""
    spec = mujoco.MjSpec.from_file(str(asset_path(scene_file)))
    z = rails.rail_height
    _add_arm(
        spec, GRIPPER_ARM, "gripper.xml", [rails.gripper_rail_x, 0.0, z], 0.0,
        (GRIPPER_BIT, CAMERA_BIT),
    )  # fmt: skip
    _add_arm(
        spec, CAMERA_ARM, "camera_mount.xml", [rails.camera_rail_x, 0.0, z], np.pi,
        (CAMERA_BIT, GRIPPER_BIT),
    )  # fmt: skip
    spec.camera(CAMERA_ARM + CAMERA_NAME).name = CAMERA_NAME
    overview = spec.camera(OVERVIEW_CAMERA)
    overview.pos = overview.pos + np.array([0.0, 0.0, z])  # it rises with the rails
    return spec


def robot_spec(spec: mujoco.MjSpec, excluded_bodies: Sequence[str]) -> mujoco.MjSpec:
    """A copy of ``spec`` for the IK: without the named bodies (a task's movable objects) and
    with the elbows kept on one side of the stretched arm.

    What stays (room, furniture, rails, arms, tools) is what the arms must avoid and move.
    joint4's range [-0.19, 3.93] spans both elbow branches, which meet at the stretched arm
    (joint4 = 2.742, a singularity); a differential IK that crosses into the other branch can
    get stuck against the joint limit there, so the IK model stops at ``ELBOW_IK_MAX``."""
    robot = spec.copy()
    for name in excluded_bodies:
        body = robot.body(name)
        if body is None:
            raise InvalidArgumentError(f"no body named {name!r} to leave out of the IK model")
        robot.delete(body)
    for arm in (GRIPPER_ARM, CAMERA_ARM):
        joint = robot.joint(arm + "joint4")
        joint.range = [joint.range[0], ELBOW_IK_MAX]
    return robot


def joint_qpos_indices(model: mujoco.MjModel, names: tuple[str, ...]) -> np.ndarray:
    """qpos addresses of single-dof joints, in the order given."""
    return np.array([model.jnt_qposadr[model.joint(n).id] for n in names], dtype=int)


def joint_dof_indices(model: mujoco.MjModel, names: tuple[str, ...]) -> np.ndarray:
    """qvel addresses of single-dof joints, in the order given."""
    return np.array([model.jnt_dofadr[model.joint(n).id] for n in names], dtype=int)


def joint_actuator_indices(model: mujoco.MjModel, names: tuple[str, ...]) -> np.ndarray:
    """The actuator driving each named joint, in the order given."""
    by_joint = {
        int(model.actuator_trnid[i, 0]): i
        for i in range(model.nu)
        if model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
    }
    return np.array([by_joint[model.joint(n).id] for n in names], dtype=int)


def joint_ranges(model: mujoco.MjModel, names: tuple[str, ...]) -> np.ndarray:
    """(n, 2) joint ranges in the order given."""
    return np.array([model.jnt_range[model.joint(n).id] for n in names])
