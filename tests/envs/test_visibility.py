"""``info["object_pixels"]`` / ``info["target_pixels"]``: what the arm camera shows of the
task's object and target, on reset and every step, checked against an independent count
from MuJoCo's segmentation renderer."""

from __future__ import annotations

import pickle

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import drift_envs
from drift_envs import InvalidArgumentError
from drift_envs.mvs_env import MVSEnv
from drift_envs.tasks.pick_place import PickPlaceTask
from tests.envs.helpers import FIRST_IMAGE_SHOWS_OBJECT, viewpoint_geoms

KEYS = ("object_pixels", "target_pixels")


def _independent_counts(env: MVSEnv) -> dict[str, int]:
    """The same counts from a renderer of our own, at the env's image size."""
    renderer = mujoco.Renderer(env.model, height=env.height, width=env.width)
    renderer.enable_segmentation_rendering()
    seen = viewpoint_geoms(env, renderer)
    renderer.close()
    task, model = env.task, env.model
    counts = {}
    for key, names in (("object_pixels", task.object_geoms), ("target_pixels", task.target_geoms)):
        ids = [model.geom(name).id for name in names]
        counts[key] = int(np.isin(seen, ids).sum())
    return counts


@pytest.mark.parametrize("obs_type", ["pixels_agent_pos", "pixels"])
@pytest.mark.parametrize("env_id", drift_envs.ENV_IDS)
def test_pixel_envs_report_what_the_camera_shows_on_reset_and_every_step(env_id, obs_type):
    env = gym.make(env_id, obs_type=obs_type, width=80, height=60)
    base = env.unwrapped
    expert = drift_envs.make_expert(base)
    _, info = env.reset(seed=3)
    expert.reset()
    assert {k: info[k] for k in KEYS} == _independent_counts(base)
    if env_id in FIRST_IMAGE_SHOWS_OBJECT:
        assert info["object_pixels"] >= 20  # the object is in view at reset
        steps = 12
    else:  # hidden at first: the expert's camera needs a few more steps to see it
        assert info["object_pixels"] < 20
        steps = 40
    seen = []
    for _ in range(steps):
        _, _, _, _, info = env.step(expert.act())
        assert {k: info[k] for k in KEYS} == _independent_counts(base)
        assert all(isinstance(info[k], int) and 0 <= info[k] <= 80 * 60 for k in KEYS)
        seen.append(info["object_pixels"])
    assert len(set(seen)) > 1  # the counts follow the state, they are not the reset's
    env.close()


def test_state_envs_count_only_when_asked():
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state")
    _, info = env.reset(seed=0)
    assert set(info) == {"is_success"}  # no rendering unless asked: state needs no OpenGL
    with pytest.raises(InvalidArgumentError, match="visibility=True"):
        env.unwrapped.visible_pixels()
    env.close()
    env = gym.make("DriftMVS-Microwave-v0", obs_type="state", visibility=True)
    _, info = env.reset(seed=0)
    assert {k: info[k] for k in KEYS} == _independent_counts(env.unwrapped)
    base = env.unwrapped
    hold = base.action_layout.to_normalised(base.agent_pos_physical()).astype(np.float32)
    _, _, _, _, info = env.step(hold)
    assert {k: info[k] for k in KEYS} == env.unwrapped.visible_pixels()
    env.close()
    env = gym.make("DriftMVS-PickPlace-v0", visibility=False)
    assert set(env.reset(seed=0)[1]) == {"is_success"}
    env.close()


def test_a_hidden_object_counts_zero_pixels():
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state", visibility=True).unwrapped
    env.reset(seed=0)
    assert env.visible_pixels()["object_pixels"] > 0
    env.task.place_cube(env.data, np.array([0.45, -0.45, 0.025]))  # out of the image
    mujoco.mj_forward(env.model, env.data)
    assert env.visible_pixels()["object_pixels"] == 0
    # Under the gripper's fingers, seen from the camera: partly hidden by the hand.
    open_view = env.visible_pixels()
    env.task.place_cube(env.data, np.array([0.45, -0.025, 0.025]))
    mujoco.mj_forward(env.model, env.data)
    below = env.visible_pixels()["object_pixels"]
    assert 0 < below != open_view["object_pixels"]
    env.close()


def test_a_copy_counts_with_its_own_renderer():
    env = gym.make("DriftMVS-PickPlace-v0").unwrapped
    _, info = env.reset(seed=1)
    copy = pickle.loads(pickle.dumps(env))
    _, copied = copy.reset(seed=1)
    assert {k: copied[k] for k in KEYS} == {k: info[k] for k in KEYS}
    env.close()
    copy.close()


def test_bad_visibility_arguments_are_refused():
    with pytest.raises(InvalidArgumentError, match="visibility must be True, False or None"):
        gym.make("DriftMVS-PickPlace-v0", visibility="yes")

    class Blind(PickPlaceTask):
        object_geoms = ()

    with pytest.raises(InvalidArgumentError, match=r"Blind\.object_geoms"):
        MVSEnv(Blind(), obs_type="state", visibility=True)

    class Misnamed(PickPlaceTask):
        target_geoms = ("no_such_geom",)

    with pytest.raises(InvalidArgumentError, match="no_such_geom"):
        MVSEnv(Misnamed(), obs_type="state", visibility=True)
