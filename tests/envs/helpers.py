"""Helpers for the environment tests (envs per IK backend, actions from physical targets,
expert rollouts)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import drift_envs
from drift_envs import scene
from drift_envs.mvs_env import MVSEnv
from drift_envs.tasks.pick_place import PickPlaceEnv

IK_BACKENDS = ("mink", "placo")
#: The tasks whose start pose shows the object in the first image (the occluded task hides
#: it on purpose).
FIRST_IMAGE_SHOWS_OBJECT = ("DriftMVS-PickPlace-v0", "DriftMVS-Microwave-v0")


def make_env(ik_backend: str = "mink", **kwargs) -> PickPlaceEnv:
    """A state-observation env with the IK backend (placo: skipped without the extra)."""
    if ik_backend == "placo":
        pytest.importorskip("placo")
    return PickPlaceEnv(obs_type="state", ik_backend=ik_backend, **kwargs)


EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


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


def finish(env: gym.Env, expert, limit: int = 500) -> bool:
    """Let the expert act until the episode ends or ``limit`` steps; return the success."""
    for _ in range(limit):
        _, _, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            return bool(info["is_success"])
    return False


def expert_success_rate(
    env_id: str, action_space: str, seeds: range, ik_backend: str = "mink"
) -> float:
    """The scripted expert's success rate from reset over ``seeds`` (state observations)."""
    if ik_backend == "placo":
        pytest.importorskip("placo")
    env = gym.make(env_id, obs_type="state", action_space=action_space, ik_backend=ik_backend)
    expert = drift_envs.make_expert(env)
    successes = []
    for seed in seeds:
        env.reset(seed=seed)
        expert.reset()
        successes.append(finish(env, expert))
    env.close()
    return float(np.mean(successes))


def viewpoint_geoms(env: MVSEnv, renderer: mujoco.Renderer) -> np.ndarray:
    """The geom id seen at each pixel of the ``viewpoint`` image (-1 where no geom is seen),
    from ``renderer``'s segmentation pass (a renderer with segmentation enabled)."""
    renderer.update_scene(env.data, camera=scene.CAMERA_NAME)
    segmentation = renderer.render()
    is_geom = segmentation[:, :, 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
    return np.where(is_geom, segmentation[:, :, 0], -1)


def object_geom(env: MVSEnv) -> int:
    """The geom of the task's object: the cube (pick and place) or the handle (microwave)."""
    task = env.task
    return task.cube_geom if hasattr(task, "cube_geom") else task.handle_geom


def object_pixels(env: MVSEnv, renderer: mujoco.Renderer) -> int:
    """How many ``viewpoint`` pixels show the task's object (occlusion counted)."""
    return int(np.count_nonzero(viewpoint_geoms(env, renderer) == object_geom(env)))


def pad_centroids(env: MVSEnv, renderer: mujoco.Renderer) -> list[tuple[int, np.ndarray]]:
    """Pixel count and centroid (row, col) of each finger pad in the ``viewpoint`` image,
    from ``renderer``'s segmentation pass."""
    geom_ids = viewpoint_geoms(env, renderer)
    found = []
    for name in scene.PAD_GEOMS:
        rows, cols = np.nonzero(geom_ids == env.model.geom(name).id)
        centroid = np.array([rows.mean(), cols.mean()]) if rows.size else np.full(2, np.nan)
        found.append((int(rows.size), centroid))
    return found
