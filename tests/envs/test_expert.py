"""The scripted pick-and-place expert: success rate and taking over from any state."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import drift_envs
from drift_envs.errors import InvalidArgumentError
from drift_envs.tasks.pick_place import PickPlaceEnv
from tests.envs.helpers import IK_BACKENDS, expert_success_rate, finish


@pytest.mark.slow
@pytest.mark.parametrize("ik_backend", IK_BACKENDS)
def test_expert_succeeds_on_at_least_95_percent_of_seeds_0_to_99(ik_backend):
    rate = expert_success_rate("DriftMVS-PickPlace-v0", "reduced_ee", range(100), ik_backend)
    print(f"expert success on seeds 0-99 with {ik_backend}: {rate:.2f}")
    assert rate >= 0.95


@pytest.mark.slow
@pytest.mark.parametrize("action_space", ["ee", "joint"])
def test_expert_acts_in_the_other_action_spaces(action_space):
    assert expert_success_rate("DriftMVS-PickPlace-v0", action_space, range(100, 110)) >= 0.9


def test_make_expert_rejects_other_envs():
    with pytest.raises(InvalidArgumentError, match="MVS environment"):
        drift_envs.make_expert(gym.make("CartPole-v1"))


def test_expert_actions_are_valid_actions():
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state")
    expert = drift_envs.make_expert(env)
    env.reset(seed=0)
    for _ in range(20):
        action = expert.act()
        assert env.action_space.contains(action)
        env.step(action)


def test_takes_over_after_a_learner_wandered_off():
    """Random actions first (the gripper anywhere, open or closed), then the expert."""
    env = PickPlaceEnv(obs_type="state")
    expert = drift_envs.make_expert(env)
    results = []
    for seed in range(10):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        action = rng.uniform(-1, 1, 10)
        action[2] = rng.uniform(-0.3, 1.0)  # not below the floor for long
        for _ in range(40):
            env.step(action.astype(np.float32))
        expert.reset()
        results.append(finish(env, expert, 460))
    assert all(results)


def _expert_lifts_the_cube(seed: int):
    """An env and its expert, run until the expert holds the cube above the floor."""
    env = PickPlaceEnv(obs_type="state")
    expert = drift_envs.make_expert(env)
    env.reset(seed=seed)
    expert.reset()
    for _ in range(300):
        env.step(expert.act())
        if expert.grasped() and env.task.cube_pos(env.data)[2] > 0.06:
            break
    assert expert.grasped()
    return env, expert


def test_takes_over_with_the_cube_already_grasped():
    """A fresh expert (no memory) given a state where the cube is held mid-air."""
    env, _ = _expert_lifts_the_cube(seed=4)
    fresh = drift_envs.make_expert(env)
    assert finish(env, fresh, 300)


def test_recovers_when_the_cube_is_dropped_elsewhere():
    env, expert = _expert_lifts_the_cube(seed=5)
    # Knock the cube out of the hand: put it somewhere else on the floor, turned.
    env.task.place_cube(env.data, np.array([0.55, -0.15, 0.025]), yaw=0.6)
    assert finish(env, expert, 500)
    assert np.linalg.norm(env.task.cube_pos(env.data) - env.task.target_pos) < 0.05
