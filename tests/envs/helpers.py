"""Helpers for the environment tests (envs per IK backend, actions from physical targets)."""

from __future__ import annotations

import numpy as np
import pytest

from drift_envs.tasks.pick_place import PickPlaceEnv

IK_BACKENDS = ("mink", "placo")


def make_env(ik_backend: str = "mink", **kwargs) -> PickPlaceEnv:
    """A state-observation env with the IK backend (placo: skipped without the extra)."""
    if ik_backend == "placo":
        pytest.importorskip("placo")
    return PickPlaceEnv(obs_type="state", ik_backend=ik_backend, **kwargs)


def hold_action(env: PickPlaceEnv) -> np.ndarray:
    """The action that asks for the current measured pose (reduced_ee space)."""
    return env.action_layout.to_normalised(env.agent_pos_physical()).astype(np.float32)


def reduced_action(
    env: PickPlaceEnv,
    tcp: np.ndarray,
    euler: np.ndarray = (0.0, 0.0, 0.0),
    camera: np.ndarray | None = None,
    opening: float = 0.085,
) -> np.ndarray:
    """A reduced_ee action from physical targets (camera: stay where it is)."""
    cam = env.camera_pose()[0] if camera is None else np.asarray(camera)
    physical = np.concatenate([tcp, euler, cam, [opening]])
    return env.action_layout.to_normalised(physical).astype(np.float32)


def reachable_targets(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random reachable reduced_ee target: TCP position, gripper Euler angles, camera."""
    tcp = rng.uniform([0.3, -0.2, 0.08], [0.6, 0.2, 0.35])
    euler = rng.uniform([-0.3, -0.3, -1.0], [0.3, 0.3, 1.0])
    camera = rng.uniform([0.65, -0.4, 0.35], [0.85, 0.1, 0.6])
    return tcp, euler, camera
