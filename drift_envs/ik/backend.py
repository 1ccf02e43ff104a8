"""The interface every IK backend implements (mink now; placo can follow with the same)."""

from __future__ import annotations

import abc

import numpy as np

from drift_envs.ik.targets import IKTargets


class IKBackend(abc.ABC):
    """Differential IK for both arms and both rails, stepped once per control step.

    The backend keeps its own configuration: the *commanded* joint vector (layout
    :data:`drift_envs.scene.ROBOT_JOINTS`). :meth:`solve` moves it towards the targets by a
    bounded step (joint and rail velocity limits over one control period) and returns it; the
    environment sends it to the position servos. A target out of reach gives the closest
    configuration the tasks' weighted least squares allow, never an exception or NaN.

    Attributes:
        failures: how many QP solves found no solution so far (each such step holds still).
    """

    failures: int = 0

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
