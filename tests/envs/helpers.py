"""Helpers for the environment tests (actions from physical targets)."""

from __future__ import annotations

import numpy as np

from drift_envs.tasks.pick_place import PickPlaceEnv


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
