"""The arm camera sees the work from the first frame: the task's object (the cube, the oven's
handle) is in the default 96 x 96 ``viewpoint`` image at reset and stays there while the
expert works, on the tasks that promise it (:data:`FIRST_IMAGE_SHOWS_OBJECT`; the occluded
task promises the opposite, ``tests/envs/test_occluded.py``).

"In view" means at least :data:`IN_VIEW` pixels of the object's geom in the segmentation pass
of the viewpoint camera at the env's image size (what is hidden behind the hand or the arm
does not count).
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import drift_envs
from drift_envs.mvs_env import MVSEnv
from drift_envs.visibility import IN_VIEW_PIXELS
from tests.envs.helpers import FIRST_IMAGE_SHOWS_OBJECT, IK_BACKENDS, object_pixels

IN_VIEW = IN_VIEW_PIXELS  # pixels of the object at 96 x 96


def _env(env_id: str, ik_backend: str = "mink") -> MVSEnv:
    if ik_backend == "placo":
        pytest.importorskip("placo")
    env = gym.make(env_id, obs_type="state", ik_backend=ik_backend).unwrapped
    assert (env.width, env.height) == (96, 96)  # the default image size
    return env


def _segmentation_renderer(env: MVSEnv) -> mujoco.Renderer:
    renderer = mujoco.Renderer(env.model, height=env.height, width=env.width)
    renderer.enable_segmentation_rendering()
    return renderer


def _pixels_at_reset(env: MVSEnv, seeds: range) -> np.ndarray:
    renderer = _segmentation_renderer(env)
    counts = []
    for seed in seeds:
        env.reset(seed=seed)
        counts.append(object_pixels(env, renderer))
    renderer.close()
    return np.array(counts)


def test_the_tasks_that_promise_a_first_view_are_registered():
    assert set(FIRST_IMAGE_SHOWS_OBJECT) < set(drift_envs.ENV_IDS)


@pytest.mark.parametrize("env_id", FIRST_IMAGE_SHOWS_OBJECT)
def test_the_object_is_in_view_at_reset_on_seeds_0_to_19(env_id):
    env = _env(env_id)
    counts = _pixels_at_reset(env, range(20))
    hidden = {seed: int(c) for seed, c in enumerate(counts) if c < IN_VIEW}
    assert not hidden, f"object pixels below {IN_VIEW} at reset for seeds {hidden}"
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("ik_backend", IK_BACKENDS)
@pytest.mark.parametrize("env_id", FIRST_IMAGE_SHOWS_OBJECT)
def test_the_object_is_in_view_at_reset_on_95_of_seeds_0_to_99(env_id, ik_backend):
    env = _env(env_id, ik_backend)
    counts = _pixels_at_reset(env, range(100))
    in_view = int(np.count_nonzero(counts >= IN_VIEW))
    print(f"{env_id} ({ik_backend}): in view at reset on {in_view}/100 seeds, median "
          f"{np.median(counts):.0f} px, fewest {counts.min()} px")  # fmt: skip
    assert in_view >= 95
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("env_id", FIRST_IMAGE_SHOWS_OBJECT)
def test_the_object_stays_in_view_while_the_expert_works(env_id):
    """Every step of ten expert episodes, from reset to success."""
    env = _env(env_id)
    expert = drift_envs.make_expert(env)
    renderer = _segmentation_renderer(env)
    fractions = []
    for seed in range(10):
        env.reset(seed=seed)
        expert.reset()
        counts = [object_pixels(env, renderer)]
        terminated = False
        while not terminated and len(counts) <= 500:
            _, _, terminated, _, _ = env.step(expert.act())
            counts.append(object_pixels(env, renderer))
        assert terminated, f"seed {seed}: the expert did not succeed"
        fractions.append(float(np.mean(np.array(counts) >= IN_VIEW)))
    print(f"{env_id}: object in view on {np.mean(fractions):.3f} of the expert's steps")
    assert min(fractions) >= 0.95, fractions
    renderer.close()
    env.close()
