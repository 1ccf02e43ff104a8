"""Inverse kinematics for the dual-arm MVS robot, behind a small backend interface."""

from __future__ import annotations

from typing import Any

import mujoco

from drift_envs.errors import InvalidArgumentError
from drift_envs.ik.backend import IKBackend
from drift_envs.ik.targets import IKTargets

IK_BACKENDS = ("mink", "placo")

__all__ = ["IK_BACKENDS", "IKBackend", "IKTargets", "make_ik_backend"]


def make_ik_backend(name: str, model: mujoco.MjModel, **kwargs: Any) -> IKBackend:
    """Build the IK backend ``name`` for the robot model; keywords go to its constructor."""
    if name == "mink":
        from drift_envs.ik.mink_backend import MinkIK

        return MinkIK(model, **kwargs)
    if name == "placo":  # needs the optional extra: pip install "drift-mvs[placo]"
        from drift_envs.ik.placo_backend import PlacoIK

        return PlacoIK(model, **kwargs)
    raise InvalidArgumentError(f"ik_backend must be one of {IK_BACKENDS}, got {name!r}")
