"""The scripted experts: success rate, acting from any state, the registry, the grasp state
machine they share."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import drift_envs
from drift_envs.errors import InvalidArgumentError
from drift_envs.experts import EXPERTS
from drift_envs.experts.base import CLOSE_STEPS, CLOSED, OPEN
from drift_envs.experts.pick_place import PickPlaceExpert
from drift_envs.mvs_env import MVSEnv
from drift_envs.tasks.base import Task
from drift_envs.tasks.pick_place import PickPlaceEnv, PickPlaceTask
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


def test_acts_after_a_learner_wandered_off():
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


def test_a_fresh_expert_acts_with_the_cube_already_grasped():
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


class _SmallerCubeTask(PickPlaceTask):
    """A task subclass (same scene): it gets its parent's expert."""


class _EmptyRoomTask(Task):
    """The robot alone in the pick-and-place room: a task nobody wrote an expert for."""

    scene_xml = "pick_place.xml"
    ik_excluded_bodies = ("cube", "target")

    def start_targets(self):
        return PickPlaceTask().start_targets()

    def bind(self, model):
        pass

    def reset(self, model, data, rng):
        pass

    def environment_state(self, model, data):
        return np.zeros(0)

    def is_success(self, model, data):
        return False

    def dense_reward(self, model, data):
        return 0.0


def test_experts_are_looked_up_by_task_and_task_subclasses_inherit_them():
    assert EXPERTS[PickPlaceTask] is PickPlaceExpert
    env = MVSEnv(_SmallerCubeTask(), obs_type="state")
    assert type(drift_envs.make_expert(env)) is PickPlaceExpert
    env.close()
    empty = MVSEnv(_EmptyRoomTask(), obs_type="state")
    empty.reset(seed=0)
    empty.step(empty.action_space.sample())  # a working env ...
    with pytest.raises(InvalidArgumentError, match="no scripted expert for the task"):
        drift_envs.make_expert(empty)  # ... without an expert
    empty.close()


@pytest.mark.parametrize("env_id", drift_envs.ENV_IDS)
def test_closing_on_nothing_lasts_close_steps_then_the_fingers_open(env_id):
    """The shared grasp state machine: once the fingers start closing the expert keeps them
    closing for exactly CLOSE_STEPS steps, and opens when nothing was caught."""
    env = gym.make(env_id, obs_type="state").unwrapped
    expert = drift_envs.make_expert(env)
    env.reset(seed=0)
    expert.reset()

    def commanded_opening(action: np.ndarray) -> float:
        return float(env.action_layout.to_physical(action)[-1])

    for _ in range(300):
        action = expert.act()
        if commanded_opening(action) == CLOSED:
            break
        env.step(action)
    assert commanded_opening(action) == CLOSED, "the expert never closed the fingers"
    # Take the object away as the fingers start to close (contacts updated at once).
    if isinstance(env.task, PickPlaceTask):  # pick and place, occluded
        env.task.place_cube(env.data, np.array([0.2, 0.4, 0.025]))
    else:
        env.task.set_door(env.data, 0.3)
    mujoco.mj_forward(env.model, env.data)
    assert not expert.holding()
    env.step(action)
    closed = 1
    while commanded_opening(action := expert.act()) == CLOSED:
        closed += 1
        env.step(action)
        assert closed <= CLOSE_STEPS + 1
    assert closed == CLOSE_STEPS
    assert commanded_opening(action) == OPEN
    env.close()
