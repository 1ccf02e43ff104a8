"""Parallel environments: Gymnasium's async vector env, pickling, one GL context per worker."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest

import drift_envs
from tests.envs.helpers import FIRST_IMAGE_SHOWS_OBJECT

KWARGS = {"width": 32, "height": 32, "reward_type": "dense"}
STEPS = 20


def _single_rollouts(env_id: str, seed: int, actions: np.ndarray) -> list[tuple[list, list]]:
    """Each env of a vector, run one by one: (observations, rewards) per env."""
    runs = []
    for i in range(actions.shape[1]):
        env = gym.make(env_id, **KWARGS)
        obs, _ = env.reset(seed=seed + i)
        observations, rewards = [obs], []
        for t in range(len(actions)):
            obs, reward, *_ = env.step(actions[t, i])
            observations.append(obs)
            rewards.append(reward)
        env.close()
        runs.append((observations, rewards))
    return runs


@pytest.mark.parametrize("env_id", drift_envs.ENV_IDS)
def test_async_vector_rollouts_equal_the_same_seeds_run_one_by_one(env_id):
    # Render here first: the forked workers must still make their own contexts and render.
    probe = gym.make(env_id, **KWARGS)
    probe.reset(seed=0)
    probe.unwrapped.render_viewpoint()
    actions = np.random.default_rng(1).uniform(-1, 1, (STEPS, 4, 10)).astype(np.float32)
    vec = gym.make_vec(env_id, num_envs=4, vectorization_mode="async", **KWARGS)
    assert isinstance(vec, gym.vector.AsyncVectorEnv)
    vec.reset_async(seed=100)
    obs, _ = vec.reset_wait(timeout=120)  # a worker that cannot render hangs: fail instead
    states = [state["environment_state"] for state in vec.call("state_observation")]
    assert not np.array_equal(states[0], states[1])  # the workers' seeds differ
    vec_obs, vec_rewards = [obs], []
    for t in range(STEPS):
        obs, reward, terminated, truncated, _ = vec.step(actions[t])
        assert not (terminated.any() or truncated.any())
        vec_obs.append(obs)
        vec_rewards.append(reward)
    vec.close()
    for i, (observations, rewards) in enumerate(_single_rollouts(env_id, 100, actions)):
        for t, single in enumerate(observations):
            np.testing.assert_array_equal(
                vec_obs[t]["pixels"]["viewpoint"][i], single["pixels"]["viewpoint"]
            )
            np.testing.assert_array_equal(vec_obs[t]["agent_pos"][i], single["agent_pos"])
        np.testing.assert_array_equal(np.array(vec_rewards)[:, i], rewards)
        assert min(rewards) > 0.0  # dense rewards: something real was compared
    first = vec_obs[0]["pixels"]["viewpoint"]
    assert first.std() > 10
    if env_id in FIRST_IMAGE_SHOWS_OBJECT:  # the seeds' objects show at reset
        assert not np.array_equal(first[0], first[1])
    probe.close()


def test_forkserver_workers_render_too():
    """Workers that start fresh (forkserver, spawn) import drift_envs and render on their own."""
    vec = gym.make_vec(
        "DriftMVS-PickPlace-v0",
        num_envs=2,
        vectorization_mode="async",
        vector_kwargs={"context": "forkserver"},
        **KWARGS,
    )
    obs, _ = vec.reset(seed=3)
    single = gym.make("DriftMVS-PickPlace-v0", **KWARGS)
    for i in range(2):
        expected, _ = single.reset(seed=3 + i)
        np.testing.assert_array_equal(
            obs["pixels"]["viewpoint"][i], expected["pixels"]["viewpoint"]
        )
    vec.close()
    single.close()


@pytest.mark.parametrize("env_id", drift_envs.ENV_IDS)
def test_envs_pickle_mid_episode_even_after_rendering(env_id):
    env = gym.make(env_id, render_mode="rgb_array", render_width=64, render_height=48, **KWARGS)
    env.reset(seed=4)
    env.render()
    action = np.full(10, 0.2, np.float32)
    for _ in range(5):
        env.step(action)
    copy = pickle.loads(pickle.dumps(env))
    for _ in range(5):
        a, b = env.step(action)[0], copy.step(action)[0]
        np.testing.assert_array_equal(a["pixels"]["viewpoint"], b["pixels"]["viewpoint"])
        np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
    np.testing.assert_array_equal(env.render(), copy.render())
    env.close()
    copy.close()
