"""Turn an expert's end-effector command into an action of the env's action space."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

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

if TYPE_CHECKING:
    from drift_envs.mvs_env import MVSEnv


@dataclass
class ExpertCommand:
    """A gripper pose, a camera position and an opening.

    The orientation is given by the action spaces' Euler angles relative to the top-down
    grasp: a top-down grasp turned by ``yaw`` leaves ``roll`` and ``pitch`` at zero.
    """

    tcp_pos: np.ndarray
    yaw: float
    camera_pos: np.ndarray
    opening: float
    roll: float = 0.0
    pitch: float = 0.0

    def euler(self) -> np.ndarray:
        return np.array([self.roll, self.pitch, self.yaw])


def step_towards(current: np.ndarray, goal: np.ndarray, max_step: float) -> np.ndarray:
    """``current`` moved straight towards ``goal`` by at most ``max_step`` (a commanded
    position advancing at bounded speed)."""
    step = np.asarray(goal, dtype=float) - current
    dist = float(np.linalg.norm(step))
    return current + (step if dist <= max_step else step * (max_step / dist))


def make_joint_ik(env: MVSEnv) -> IKBackend:
    """An IK of the expert's own (same backend and settings as the env's), for joint actions."""
    return make_ik_backend(
        env.ik_backend_name,
        env.robot_model,
        posture=env.start_q,
        look_at_offset=env.look_at_offset,
        dt=env.control_dt,
    )


def command_to_action(
    env: MVSEnv, command: ExpertCommand, joint_ik: IKBackend | None = None
) -> np.ndarray:
    """The normalised action in ``env``'s action space that asks for ``command``.

    ``reduced_ee`` takes it as it is; ``ee`` adds the camera orientation the env's IK would
    choose (looking at the TCP target with a level image); ``joint`` runs ``joint_ik`` (kept in
    step with the measured joints) one control step towards it.
    """
    layout = env.action_layout
    opening = float(command.opening)
    if layout.name == "reduced_ee":
        physical = np.concatenate([command.tcp_pos, command.euler(), command.camera_pos, [opening]])
    elif layout.name == "ee":
        look_at = (
            command.tcp_pos
            + from_relative_euler(command.euler(), GRIPPER_DOWN) @ env.look_at_offset
        )
        cam_euler = relative_euler(level_look_at(command.camera_pos, look_at), CAMERA_FORWARD)
        physical = np.concatenate(
            [command.tcp_pos, command.euler(), command.camera_pos, cam_euler, [opening]]
        )
    else:
        if joint_ik is None:
            raise InvalidArgumentError("a joint-space expert needs its own IK (make_joint_ik)")
        if np.max(np.abs(joint_ik.q - env.robot_q())) > 0.1:
            joint_ik.reset(env.robot_q())  # the arm went elsewhere: take over from there
        targets = IKTargets(
            tcp_pos=command.tcp_pos,
            tcp_rot=from_relative_euler(command.euler(), GRIPPER_DOWN),
            camera_pos=command.camera_pos,
            opening=opening,
        )
        physical = np.concatenate([joint_ik.solve(targets), [opening]])
    return np.clip(layout.to_normalised(physical), -1.0, 1.0).astype(np.float32)
