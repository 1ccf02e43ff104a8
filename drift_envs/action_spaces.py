"""The three action spaces as objects, each holding both directions of its mapping.

- Env side: :meth:`ActionSpace.servo_targets` turns an action (physical units) into the
  position servos' targets: through the IK for the end-effector spaces (``reduced_ee``,
  ``ee``), directly for ``joint``.
- Expert side: :meth:`ActionSpace.encoder` gives a :class:`CommandEncoder` that turns a
  scripted expert's :class:`ExpertCommand` (a gripper pose, a camera position, an opening)
  into a normalised action of the space.

The layouts (names and bounds) are in :mod:`drift_envs.spaces`. An env makes its space with
:func:`make_action_space`; it is ``env.actions``.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, ClassVar

import mujoco
import numpy as np

from drift_envs.errors import InvalidArgumentError
from drift_envs.ik import IKBackend, IKTargets, make_ik_backend
from drift_envs.rotations import (
    CAMERA_FORWARD,
    GRIPPER_DOWN,
    from_relative_euler,
    level_look_at,
    relative_euler,
)
from drift_envs.scene import CAMERA_ARM, ROBOT_JOINTS
from drift_envs.spaces import EE, REDUCED_EE, ActionLayout, joint_layout

if TYPE_CHECKING:
    from drift_envs.mvs_env import MVSEnv

# A joint-space expert's own IK is moved back to the measured joints when it is this far
# (rad or m, any joint) from them: a learner acted, or the arm was stopped by something.
JOINT_RESYNC = 0.1
# The camera's joints in the robot joint vector: its rail and its arm's seven joints.
CAMERA_JOINTS = np.array(
    [i for i, name in enumerate(ROBOT_JOINTS) if name.startswith(CAMERA_ARM)], dtype=int
)


@dataclass(frozen=True)
class ServoTargets:
    """What the position servos are sent for one control step.

    Attributes:
        q: the robot joint vector (16,), layout :data:`drift_envs.scene.ROBOT_JOINTS`.
        opening: the gripper opening (m).
        velocity: the velocity (16,) at which ``q`` moves, for the servos' velocity
            feed-forward; ``None``: no feed-forward (the target is held as it is).
    """

    q: np.ndarray
    opening: float
    velocity: np.ndarray | None = None


@dataclass(frozen=True)
class ExpertCommand:
    """A scripted expert's command for one step, in physical units.

    Attributes:
        tcp_pos: gripper TCP position (3,), world frame (m).
        tcp_euler: gripper roll, pitch, yaw (3,) relative to the top-down grasp (rad), the
            action spaces' convention.
        camera_pos: camera position (3,), world frame (m).
        opening: gripper opening (m).
    """

    tcp_pos: np.ndarray
    tcp_euler: np.ndarray
    camera_pos: np.ndarray
    opening: float

    def tcp_rot(self) -> np.ndarray:
        return from_relative_euler(self.tcp_euler, GRIPPER_DOWN)


class CommandEncoder(abc.ABC):
    """Turns expert commands into actions of one env's action space. One per expert: it may
    keep state (the joint space's own IK), which :meth:`reset` clears."""

    def __init__(self, space: ActionSpace, env: MVSEnv):
        self.space = space
        self.env = env

    def reset(self) -> None:  # noqa: B027 (most encoders keep no state)
        """Forget any state: the next command starts from the measured robot."""

    @abc.abstractmethod
    def physical(self, command: ExpertCommand) -> np.ndarray:
        """The action, in physical units, that asks for ``command``."""

    def __call__(self, command: ExpertCommand) -> np.ndarray:
        """The normalised action (float32, clipped to [-1, 1]) that asks for ``command``."""
        normalised = self.space.layout.to_normalised(self.physical(command))
        return np.clip(normalised, -1.0, 1.0).astype(np.float32)


class ActionSpace(abc.ABC):
    """One action space of an MVS env: its layout and both directions of its mapping."""

    name: ClassVar[str]

    def __init__(self, layout: ActionLayout):
        self.layout = layout

    @classmethod
    @abc.abstractmethod
    def for_model(cls, model: mujoco.MjModel, rail_height: float) -> ActionSpace:
        """The space of a simulation model whose rails stand ``rail_height`` m above the
        floor."""

    @property
    def dim(self) -> int:
        return self.layout.dim

    @abc.abstractmethod
    def servo_targets(self, physical: np.ndarray, ik: IKBackend) -> ServoTargets:
        """The servo targets for an action in physical units (``ik``: the env's IK)."""

    @abc.abstractmethod
    def encoder(self, env: MVSEnv) -> CommandEncoder:
        """A new encoder of expert commands into this space's actions, for ``env``."""

    @abc.abstractmethod
    def hold_camera(self, physical: np.ndarray, env: MVSEnv) -> np.ndarray:
        """``physical`` with its camera part replaced so that the camera stays where it
        started (``camera="fixed"``); a new array."""


class _EndEffectorSpace(ActionSpace):
    """An end-effector space: actions are IK targets, solved one control step at a time."""

    @abc.abstractmethod
    def ik_targets(self, physical: np.ndarray) -> IKTargets:
        """The IK targets an action in physical units asks for."""

    def servo_targets(self, physical: np.ndarray, ik: IKBackend) -> ServoTargets:
        targets = self.ik_targets(physical)
        q_before = ik.q
        q = ik.solve(targets)
        return ServoTargets(q, float(targets.opening), (q - q_before) / ik.dt)


class ReducedEESpace(_EndEffectorSpace):
    """``"reduced_ee"`` (10): TCP position and Euler angles, camera position, opening; the IK
    points the camera at the look-at point with a level image."""

    name = "reduced_ee"

    @classmethod
    def for_model(cls, model: mujoco.MjModel, rail_height: float) -> ReducedEESpace:
        return cls(REDUCED_EE.raised(rail_height))

    def ik_targets(self, physical: np.ndarray) -> IKTargets:
        return IKTargets(
            tcp_pos=physical[:3],
            tcp_rot=from_relative_euler(physical[3:6], GRIPPER_DOWN),
            camera_pos=physical[6:9],
            opening=float(physical[9]),
        )

    def encoder(self, env: MVSEnv) -> CommandEncoder:
        return _ReducedEncoder(self, env)

    def hold_camera(self, physical: np.ndarray, env: MVSEnv) -> np.ndarray:
        held = physical.copy()
        held[6:9] = env.start_camera_pos  # the IK still points it at the look-at point
        return held


class EESpace(_EndEffectorSpace):
    """``"ee"`` (13): as ``reduced_ee`` with the camera's Euler angles (relative to a level
    camera looking along world -x) before the opening."""

    name = "ee"

    @classmethod
    def for_model(cls, model: mujoco.MjModel, rail_height: float) -> EESpace:
        return cls(EE.raised(rail_height))

    def ik_targets(self, physical: np.ndarray) -> IKTargets:
        return IKTargets(
            tcp_pos=physical[:3],
            tcp_rot=from_relative_euler(physical[3:6], GRIPPER_DOWN),
            camera_pos=physical[6:9],
            camera_rot=from_relative_euler(physical[9:12], CAMERA_FORWARD),
            opening=float(physical[12]),
        )

    def encoder(self, env: MVSEnv) -> CommandEncoder:
        return _EEEncoder(self, env)

    def hold_camera(self, physical: np.ndarray, env: MVSEnv) -> np.ndarray:
        """The start position, and the orientation ``reduced_ee``'s IK would give it there
        (looking at the commanded TCP's look-at point, level): the commanded orientation is
        replaced too, so that the camera cannot look elsewhere."""
        held = physical.copy()
        held[6:9] = env.start_camera_pos
        tcp_rot = from_relative_euler(physical[3:6], GRIPPER_DOWN)
        look_at = physical[:3] + tcp_rot @ env.look_at_offset
        held[9:12] = relative_euler(level_look_at(held[6:9], look_at), CAMERA_FORWARD)
        return held


class JointSpace(ActionSpace):
    """``"joint"`` (17): both rails, both arms' joints, opening; sent to the servos as they
    are (no IK, no velocity feed-forward)."""

    name = "joint"

    @classmethod
    def for_model(cls, model: mujoco.MjModel, rail_height: float) -> JointSpace:
        return cls(joint_layout(model))  # joint ranges do not depend on where the rails stand

    def servo_targets(self, physical: np.ndarray, ik: IKBackend) -> ServoTargets:
        return ServoTargets(physical[:-1], float(physical[-1]))

    def encoder(self, env: MVSEnv) -> CommandEncoder:
        return _JointEncoder(self, env)

    def hold_camera(self, physical: np.ndarray, env: MVSEnv) -> np.ndarray:
        """The camera rail and the camera arm's joints at their start values (the camera
        keeps its start pose, orientation included: no IK to point it)."""
        held = physical.copy()
        held[CAMERA_JOINTS] = env.start_q[CAMERA_JOINTS]
        return held


class _ReducedEncoder(CommandEncoder):
    def physical(self, command: ExpertCommand) -> np.ndarray:
        return np.concatenate(
            [command.tcp_pos, command.tcp_euler, command.camera_pos, [float(command.opening)]]
        )


class _EEEncoder(CommandEncoder):
    """The camera orientation the env's IK would choose: looking at the look-at point of the
    commanded TCP pose, with a level image."""

    def physical(self, command: ExpertCommand) -> np.ndarray:
        look_at = command.tcp_pos + command.tcp_rot() @ self.env.look_at_offset
        camera_euler = relative_euler(level_look_at(command.camera_pos, look_at), CAMERA_FORWARD)
        return np.concatenate(
            [
                command.tcp_pos,
                command.tcp_euler,
                command.camera_pos,
                camera_euler,
                [float(command.opening)],
            ]
        )


class _JointEncoder(CommandEncoder):
    """An IK of the expert's own (the env's backend and settings), kept in step with the
    measured joints, run one control step towards each command."""

    def __init__(self, space: ActionSpace, env: MVSEnv):
        super().__init__(space, env)
        self.ik = make_ik_backend(
            env.ik_backend_name,
            env.robot_model,
            posture=env.start_q,
            look_at_offset=env.look_at_offset,
            dt=env.control_dt,
        )
        self.reset()

    def reset(self) -> None:
        self.ik.reset(self.env.robot_q())

    def physical(self, command: ExpertCommand) -> np.ndarray:
        measured = self.env.robot_q()
        if np.max(np.abs(self.ik.q - measured)) > JOINT_RESYNC:
            self.ik.reset(measured)  # the arm went elsewhere: re-sync to where it is
        targets = IKTargets(
            tcp_pos=command.tcp_pos,
            tcp_rot=command.tcp_rot(),
            camera_pos=command.camera_pos,
            opening=float(command.opening),
        )
        return np.concatenate([self.ik.solve(targets), [float(command.opening)]])


#: The action spaces by the name the ``action_space`` keyword takes.
ACTION_SPACES: Mapping[str, type[ActionSpace]] = MappingProxyType(
    {space.name: space for space in (ReducedEESpace, EESpace, JointSpace)}
)


def make_action_space(name: str, model: mujoco.MjModel, rail_height: float) -> ActionSpace:
    """The action space called ``name`` (a key of :data:`ACTION_SPACES`) of a simulation model
    whose rails stand ``rail_height`` m above the floor (the end-effector spaces' height
    bounds rise with them)."""
    if name not in ACTION_SPACES:
        raise InvalidArgumentError(
            f"action_space must be one of {tuple(ACTION_SPACES)}, got {name!r}"
        )
    return ACTION_SPACES[name].for_model(model, rail_height)
