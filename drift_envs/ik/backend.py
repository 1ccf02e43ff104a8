"""The interface every IK backend implements (mink, placo) and the tuning they share.

Backend-neutral: nothing here imports a solver. The collision pairs both backends keep apart
are in :mod:`drift_envs.ik.collisions`, the image-roll formula in
:mod:`drift_envs.ik.image_roll`.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence

import mujoco
import numpy as np

from drift_envs import scene
from drift_envs.errors import InvalidArgumentError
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
# Joint ranges are kept this far (rad or m) from their ends.
JOINT_LIMIT_MARGIN = 0.005
# Task costs as a cost multiplying the task's residual (mink's convention; placo's weights are
# their squares): the QP weighs the squared residual with cost**2. Relative to the TCP position
# (1 per metre).
TCP_ORIENTATION_COST = 0.5
CAMERA_ORIENTATION_COST = 0.5  # a full camera orientation ("ee" space)
LOOK_AT_COST = 0.5
LEVEL_COST = 0.5
# Levenberg-Marquardt damping of the TCP, camera and look-at tasks: a far target adds
# LM_DAMPING * |cost * error|^2 to the QP's diagonal, which keeps long moves smooth.
LM_DAMPING = 1.0


def joint_speeds() -> dict[str, float]:
    """Speed limit of every robot joint (rad/s, rails m/s)."""
    return {
        name: (RAIL_SPEED if name.endswith("rail") else ARM_SPEED) for name in scene.ROBOT_JOINTS
    }


class IKBackend(abc.ABC):
    """Differential IK for both arms and both rails, stepped once per control step.

    The backend keeps its own configuration: the *commanded* joint vector (layout
    :data:`drift_envs.scene.ROBOT_JOINTS`). :meth:`solve` moves it towards the targets by a
    bounded step (joint and rail velocity limits over one control period) and returns it; the
    environment sends it to the position servos. A target out of reach gives the closest
    configuration the tasks' weighted least squares allow, never an exception or NaN.

    The constructor checks the arguments every backend takes, then builds the backend
    (:meth:`_build`).

    Args:
        model: the robot model (:func:`drift_envs.scene.robot_spec`, compiled).
        posture: preferred joint vector (16,) the posture task pulls towards.
        look_at_offset: the default look-at point, in the TCP frame (m).
        dt: control period (s); velocity limits bound each step to ``speed * dt``.
        iterations: QP solves per :meth:`solve` call (each over ``dt / iterations``).
        posture_cost: weight of the posture task on the arm joints, relative to the TCP
            position task. The rails get ten times that, so a carriage moves when the arm's
            reach needs it and otherwise stays put.

    Attributes:
        failures: how many QP solves found no solution so far (each such step holds still).
    """

    failures: int = 0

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
        self.posture_cost = float(posture_cost)
        self.look_ahead = LOOK_AHEAD
        self.failures = 0
        self._build(posture)

    @abc.abstractmethod
    def _build(self, posture: np.ndarray) -> None:
        """Set up the tasks and limits for ``self.model``; start at ``posture`` (checked)."""

    @abc.abstractmethod
    def reset(self, q: np.ndarray) -> None:
        """Set the commanded joint vector (16,), for example to the measured one."""

    @abc.abstractmethod
    def set_posture(self, q: np.ndarray) -> None:
        """Set the joint vector (16,) the posture task pulls towards."""

    @abc.abstractmethod
    def solve(self, targets: IKTargets) -> np.ndarray:
        """Advance one control step towards ``targets``; return the joint vector (16,)."""

    @property
    @abc.abstractmethod
    def q(self) -> np.ndarray:
        """The current commanded joint vector (16,), a copy."""

    def settle(self, targets: IKTargets, steps: int = 200, tol: float = 1e-6) -> np.ndarray:
        """Call :meth:`solve` until the solution stops moving (or ``steps`` calls)."""
        q = self.q
        for _ in range(steps):
            q_new = self.solve(targets)
            if np.max(np.abs(q_new - q)) < tol:
                return q_new
            q = q_new
        return q

    def _look_at_from(
        self, tcp: np.ndarray, tcp_rot: np.ndarray, tcp_target: np.ndarray | None
    ) -> np.ndarray:
        """The look-at point for a TCP at ``tcp`` (rotation ``tcp_rot``) on its way to
        ``tcp_target``: the TCP moved towards the target by at most ``LOOK_AHEAD`` (the
        camera and gripper move in the same QP, so aiming at the TCP's start of step would
        leave the camera one step behind a moving gripper), plus ``look_at_offset``."""
        if tcp_target is not None:
            ahead = np.asarray(tcp_target) - tcp
            dist = float(np.linalg.norm(ahead))
            tcp = tcp + (ahead if dist <= self.look_ahead else ahead * (self.look_ahead / dist))
        return tcp + tcp_rot @ self.look_at_offset
