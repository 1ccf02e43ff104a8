"""What the scripted experts share: commanded poses that advance at bounded speed from
wherever the robot is, the finger contacts, and a joint-space IK for ``action_space="joint"``."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from drift_envs.experts.commands import (
    ExpertCommand,
    command_to_action,
    make_joint_ik,
    step_towards,
)
from drift_envs.experts.contacts import PadContacts

if TYPE_CHECKING:
    from drift_envs.mvs_env import MVSEnv

TAKE_OVER_DISTANCE = 0.05  # m: a commanded TCP this far from the measured one restarts there


class ScriptedExpert:
    """Base of the closed-loop experts: each :meth:`act` of a subclass decides a goal from the
    simulator's state; this class keeps the commanded TCP and camera positions, moves them
    towards their goals at bounded speed, and turns them into an action."""

    def __init__(self, env: MVSEnv):
        self.env = env
        self.task = env.task
        self._contacts = PadContacts(env)
        self._joint_ik = make_joint_ik(env) if env.action_layout.name == "joint" else None
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next :meth:`act` starts from the measured state."""
        self._target: np.ndarray | None = None  # commanded TCP position
        self._camera: np.ndarray | None = None  # commanded camera position
        self._closing = 0  # steps the fingers have been closing on the object
        if self._joint_ik is not None:
            self._joint_ik.reset(self.env.robot_q())

    def _take_over(self, tcp: np.ndarray) -> None:
        """Start the commanded poses at the measured ones (first call, or after the arm went
        elsewhere than commanded: a learner acted, something pushed it)."""
        if self._target is None or np.linalg.norm(self._target - tcp) > TAKE_OVER_DISTANCE:
            self._target = tcp.copy()
        if self._camera is None:
            self._camera = self.env.camera_pose()[0]

    def _command(
        self,
        goal: np.ndarray,
        speed: float,
        euler: np.ndarray,
        camera_goal: np.ndarray,
        camera_speed: float,
        opening: float,
    ) -> np.ndarray:
        """Advance the commanded poses towards their goals; the action that asks for them."""
        assert self._target is not None and self._camera is not None
        self._target = step_towards(self._target, goal, speed)
        self._camera = step_towards(self._camera, camera_goal, camera_speed)
        roll, pitch, yaw = (float(v) for v in euler)
        command = ExpertCommand(
            self._target.copy(), yaw, self._camera.copy(), opening, roll=roll, pitch=pitch
        )
        return command_to_action(self.env, command, self._joint_ik)
