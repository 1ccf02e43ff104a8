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
    assert type(expert) is {"lift": experts.LiftExpert, "can": experts.CanExpert}[task]


def test_the_expert_succeeds_on_the_test_seeds(task_env):
    task, env, expert = task_env
    results = [episode(env, expert, seed) for seed in TEST_SEEDS]
    assert all(r["success"] for r in results), results
    longest = {"lift": 80, "can": 300}[task]  # measured: Lift about 52 steps, Can 170
    assert max(r["steps"] for r in results) < longest


def test_the_expert_recovers_from_a_learners_random_actions(task_env):
    _, env, expert = task_env
    result = episode(env, expert, 7, learner_steps=40)
    assert result["success"], result


def test_the_expert_takes_over_after_a_learner_pushed_the_object(task_env):
    """As in a gated rollout: the expert proposes an action at every learner step (not
    executed) while the learner sweeps the object aside, then takes over where it lies."""
    _, env, expert = task_env
    env.reset(seed=8)
    expert.reset()
    base = env.unwrapped
    start = base.object_pose()[0].copy()
    for offset, gripper, steps in (((0.1, 0, 0.1), -1.0, 15), ((0.1, 0, 0), -1.0, 15),
                                   ((-0.1, 0, 0), 1.0, 20)):  # fmt: skip
        for _ in range(steps):
            expert.act()  # the gate's proposal
            target = start + np.asarray(offset)
            env.step(np.concatenate([target, base.eef_quat(), [gripper]]).astype(np.float32))
    assert np.linalg.norm(base.object_pose()[0][:2] - start[:2]) > 0.04  # pushed away
    done, info = False, {}
    while not done:
        _, _, terminated, truncated, info = env.step(expert.act())
        done = terminated or truncated
    assert info["is_success"]


def move_to(env: gym.Env, offset: np.ndarray, gripper: float, steps: int = 40) -> None:
    """Drive the grip site to the object's position plus ``offset`` (as a learner might)."""
    base = env.unwrapped
    for _ in range(steps):
        target = base.object_pose()[0] + offset
        env.step(np.concatenate([target, base.eef_quat(), [gripper]]).astype(np.float32))


def test_the_expert_opens_a_closed_gripper_before_it_descends():
    """Left centred above the cube with the fingers closed, the expert opens them first (a
    descent with closed fingers would end on the cube's top), then grasps."""
    env = gym.make(robosuite_drift.TASKS["lift"])
    expert = robosuite_drift.make_expert(env)
    try:

        def closed_above_the_cube(env: gym.Env) -> None:
            move_to(env, np.array([0.0, 0.0, 0.05]), gripper=1.0)
            base = env.unwrapped
            offset = base.eef_pose()[0] - base.object_pose()[0]
            assert np.linalg.norm(offset[:2]) < experts.REACHED
            assert base.opening() < experts.OPEN_ENOUGH and not base.is_grasping()

        env.reset(seed=3)
        closed_above_the_cube(env)
        expert.reset()
        height = env.unwrapped.eef_pose()[0][2]
        first = expert.act()
        assert first[7] == experts.OPEN and first[2] >= height - 1e-6  # opens, not lower
        result = episode(env, expert, 3, prepare=closed_above_the_cube)
        assert result["success"], result
    finally:
        env.close()


def test_the_expert_rises_before_it_moves_over_the_object(task_env):
    """Left low beside the object, the expert goes straight up first (not across it)."""
    _, env, expert = task_env
    env.reset(seed=4)
    move_to(env, np.array([0.0, 0.07, 0.0]), gripper=-1.0)
    expert.reset()
    position = env.unwrapped.eef_pose()[0]
    target = expert.act()
    np.testing.assert_allclose(target[:2], position[:2], atol=1e-6)
    assert target[2] > position[2]


def test_a_grasp_that_closed_on_nothing_opens_and_starts_over():
    """Closing at the grasp point for three times the closing steps with no pad touching the
    cube (it was moved away): the expert opens, rises and forgets the grasp."""
    env = gym.make(robosuite_drift.TASKS["lift"])
    expert = robosuite_drift.make_expert(env)
    try:
        env.reset(seed=5)
        move_to(env, np.zeros(3), gripper=-1.0)  # the open fingers around the cube
        base = env.unwrapped
        assert not base.is_grasping()
        expert.reset()
        expert.closing = 3 * experts.CLOSE_STEPS  # as if it had closed that long in vain
        position = base.eef_pose()[0]
        target = expert.act()
        assert target[7] == experts.OPEN and target[2] > position[2] and expert.closing == 0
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
