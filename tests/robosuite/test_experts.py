"""The scripted experts of Lift and Can: success on the evaluation seeds, and from the states a
learner leaves (the DAgger loop hands them control mid-episode)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from tests.robosuite.robosuite_helpers import require_robosuite

require_robosuite()

import mujoco  # noqa: E402
import robosuite_drift  # noqa: E402
from robosuite_drift import experts  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

pytestmark = pytest.mark.robosuite

TEST_SEEDS = (200_000, 200_001, 200_002)  # the first test seeds: where learners are evaluated


def episode(env: gym.Env, expert, seed: int, learner_steps: int = 0, prepare=None) -> dict:
    """One episode from ``reset(seed=seed)``: random actions (a learner gone astray) for
    ``learner_steps`` steps, then the expert; its last info and length."""
    env.reset(seed=seed)
    if prepare is not None:
        prepare(env)
    expert.reset()
    env.action_space.seed(seed)
    steps, done, info = 0, False, {}
    while not done:
        if steps < learner_steps:
            action = env.action_space.sample()
        else:
            action = expert.act()
            assert action.dtype == np.float32 and env.action_space.contains(action)
        _, _, terminated, truncated, info = env.step(action)
        steps += 1
        done = terminated or truncated
    return {"success": info["is_success"], "steps": steps}


@pytest.fixture(params=tuple(robosuite_drift.TASKS), scope="module")
def task_env(request):
    env = gym.make(robosuite_drift.TASKS[request.param])
    yield request.param, env, robosuite_drift.make_expert(env)
    env.close()


def test_make_expert_gives_each_task_its_expert(task_env):
    task, _, expert = task_env
    assert type(expert) is experts.EXPERTS[task]


def test_the_expert_succeeds_on_the_test_seeds(task_env):
    task, env, expert = task_env
    results = [episode(env, expert, seed) for seed in TEST_SEEDS]
    assert all(r["success"] for r in results), results
    longest = {"lift": 80, "can": 300}[task]  # measured: Lift about 52 steps, Can 170
    assert max(r["steps"] for r in results) < longest


def test_the_expert_recovers_from_a_learners_random_actions(task_env):
    _, env, expert = task_env
    results = [episode(env, expert, seed, learner_steps=40) for seed in (7, 8)]
    assert all(r["success"] for r in results), results


def test_the_expert_starts_over_after_a_grasp_on_nothing():
    """Closed in mid-air, the fingers touch nothing: the expert opens and grasps again."""
    env = gym.make(robosuite_drift.TASKS["lift"])
    expert = robosuite_drift.make_expert(env)
    try:

        def close_above_the_cube(env: gym.Env) -> None:
            base = env.unwrapped
            position, _ = base.eef_pose()
            for _ in range(10):
                env.step(np.concatenate([position, base.eef_quat(), [1.0]]))
            assert base.opening() < experts.OPEN_ENOUGH and not base.is_grasping()

        result = episode(env, expert, 3, prepare=close_above_the_cube)
        assert result["success"], result
    finally:
        env.close()


def test_the_can_expert_picks_up_a_fallen_can():
    env = gym.make(robosuite_drift.TASKS["can"])
    expert = robosuite_drift.make_expert(env)

    def knock_over(env: gym.Env) -> None:
        base = env.unwrapped
        model, data = base._model, base._data
        address = model.jnt_qposadr[model.body(base.object.root_body).jntadr[0]]
        lying = Rotation.from_euler("xz", [np.pi / 2, 0.4]).as_quat()  # (x, y, z, w)
        data.qpos[address + 2] = 0.83
        data.qpos[address + 3 : address + 7] = lying[[3, 0, 1, 2]]
        mujoco.mj_forward(model, data)

    try:
        result = episode(env, expert, 1000, prepare=knock_over)
        assert result["success"], result
    finally:
        env.close()


def test_reset_forgets_a_grasp_in_progress(task_env):
    _, env, expert = task_env
    env.reset(seed=0)
    expert.closing = 3
    expert.reset()
    assert expert.closing == 0
