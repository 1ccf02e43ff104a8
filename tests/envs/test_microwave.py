"""DriftMVS-Microwave-v0: the counter scene, the door, sampling, success, camera and expert."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import drift_envs
from drift_envs import scene
from drift_envs.tasks.microwave import COUNTER_HEIGHT, START_TCP, MicrowaveEnv
from tests.envs.helpers import (
    expert_success_rate,
    finish,
    hold_action,
    pad_centroids,
    reduced_action,
)

ENV_ID = "DriftMVS-Microwave-v0"


@pytest.fixture(scope="module")
def env():
    e = MicrowaveEnv(obs_type="state")
    yield e
    e.close()


def test_rails_stand_on_the_counter_and_bounds_rise_with_them(env):
    model, data = env.model, env.data
    env.reset(seed=0)
    worktop = model.geom("worktop").id
    top = data.geom_xpos[worktop][2] + model.geom_size[worktop][2]
    assert top == pytest.approx(COUNTER_HEIGHT)
    for base in (scene.GRIPPER_BASE, scene.CAMERA_BASE):
        assert data.xpos[model.body(base).id][2] == pytest.approx(COUNTER_HEIGHT + 0.11)
    layout = env.action_layout
    z = layout.labels.index("tcp_z")
    assert (layout.low[z], layout.high[z]) == pytest.approx((COUNTER_HEIGHT, COUNTER_HEIGHT + 0.6))
    cam_z = layout.labels.index("camera_z")
    assert layout.low[cam_z] == pytest.approx(COUNTER_HEIGHT + 0.15)
    # agent_pos is normalised with the raised bounds: the start pose reads back as such.
    agent = env.agent_pos_layout.to_physical(env.reset(seed=0)[0]["agent_pos"])
    np.testing.assert_allclose(agent[:3], START_TCP, atol=2e-3)
    # The overview camera rose with the rails and still sees the oven.
    assert model.cam_pos0[model.camera(scene.OVERVIEW_CAMERA).id][2] > COUNTER_HEIGHT


def test_door_hinge_is_vertical_limited_damped_and_holds_still(env):
    model, data = env.model, env.data
    hinge = model.joint("door_hinge")
    assert tuple(hinge.range) == pytest.approx((-2.094, 0.0))
    assert model.dof_damping[hinge.dofadr[0]] > 0 and model.dof_frictionloss[hinge.dofadr[0]] > 0
    env.reset(seed=0)
    np.testing.assert_allclose(data.xaxis[hinge.id], [0, 0, 1], atol=1e-12)
    env.task.set_door(data, 0.3)
    for _ in range(50):  # the arm holds still in front: friction keeps the door where it is
        env.step(hold_action(env))
    assert env.task.door_opening(data) == pytest.approx(0.3, abs=1e-3)
    assert data.qvel[hinge.dofadr[0]] == pytest.approx(0.0, abs=1e-3)


def test_start_state_follows_the_documented_distribution(env):
    ovens, doors = [], []
    for seed in range(100):
        obs, _ = env.reset(seed=seed)
        doors.append(obs["environment_state"][0])
        ovens.append(obs["environment_state"][4:7])
    ovens, doors = np.array(ovens), np.array(doors)
    shift = ovens - [0.45, 0.23, COUNTER_HEIGHT]
    assert np.all(np.abs(shift[:, 0]) <= 0.03 + 1e-6) and np.all(np.abs(shift[:, 1]) <= 0.04 + 1e-6)
    np.testing.assert_allclose(shift[:, 2], 0.0, atol=1e-6)
    assert np.all((doors >= -1e-6) & (doors <= 0.1 + 1e-6))
    assert shift[:, 0].std() > 0.012 and shift[:, 1].std() > 0.016 and doors.std() > 0.02
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    np.testing.assert_array_equal(a["environment_state"], b["environment_state"])


def test_success_terminates_and_rewards(env):
    dense = MicrowaveEnv(obs_type="state", reward_type="dense")
    for e in (env, dense):
        e.reset(seed=0)
        e.task.set_door(e.data, 0.45)
        _, reward, terminated, _, info = e.step(hold_action(e))
        assert not terminated and not info["is_success"]
        assert reward == 0.0 if e is env else 0.0 < reward < 1.0
        e.task.set_door(e.data, 0.55)
        _, reward, terminated, _, info = e.step(hold_action(e))
        assert terminated and info["is_success"] and reward == 1.0
    dense.close()


def test_truncated_after_500_steps():
    env = gym.make(ENV_ID, obs_type="state")
    env.reset(seed=0)
    hold = hold_action(env.unwrapped)
    for t in range(500):
        _, _, terminated, truncated, _ = env.step(hold)
        assert not terminated and truncated == (t == 499)
    env.close()


@pytest.mark.parametrize("action_space", ["reduced_ee", "joint"])
def test_one_second_of_random_control_raises_no_warning(action_space):
    env = MicrowaveEnv(obs_type="state", action_space=action_space)
    env.reset(seed=2)
    env.action_space.seed(2)
    for _ in range(50):  # SimulationUnstableError would be raised on any warning
        obs, *_ = env.step(env.action_space.sample())
        assert all(np.all(np.isfinite(v)) for v in obs.values())
    env.close()


def test_camera_sees_the_fingertips_and_the_handle_while_the_expert_works():
    env = MicrowaveEnv(obs_type="state")
    expert = drift_envs.make_expert(env)
    env.reset(seed=1)
    renderer = mujoco.Renderer(env.model, height=192, width=192)
    renderer.enable_segmentation_rendering()
    handle = env.task.handle_geom
    checked = 0
    for t in range(500):
        _, _, terminated, _, _ = env.step(expert.act())
        if t % 20 == 19 or terminated:
            pads = pad_centroids(env, renderer)
            assert all(count > 20 for count, _ in pads), f"step {t}: a pad is out of view"
            middle = np.mean([centroid for _, centroid in pads], axis=0)
            assert np.linalg.norm(middle - 95.5) < 6.0, f"step {t}: pads at {middle}"
            checked += 1
        if terminated:
            break
    assert terminated and checked >= 4
    segmentation = renderer.render()[:, :, 0]
    assert np.count_nonzero(segmentation == handle) > 20  # the handle is in view at the end
    renderer.close()
    env.close()


@pytest.mark.slow
def test_expert_succeeds_on_at_least_95_percent_of_seeds_0_to_99():
    rate = expert_success_rate(ENV_ID, "reduced_ee", range(100))
    print(f"microwave expert success on seeds 0-99: {rate:.2f}")
    assert rate >= 0.95


@pytest.mark.parametrize("action_space", ["ee", "joint"])
def test_expert_acts_in_the_other_action_spaces(action_space):
    assert expert_success_rate(ENV_ID, action_space, range(100, 106)) >= 5 / 6


def test_acts_after_a_learner_wandered_off(env):
    """Random actions first (gripper anywhere, turned any way, door ajar), then the expert."""
    expert = drift_envs.make_expert(env)
    results = []
    for seed in range(8):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        env.task.set_door(env.data, rng.uniform(0.0, 0.4))
        action = rng.uniform(-1, 1, 10).astype(np.float32)
        for _ in range(40):
            env.step(action)
        assert not env.task.is_success(env.model, env.data)
        expert.reset()
        results.append(finish(env, expert, 460))
    assert all(results), results


def test_a_fresh_expert_acts_mid_pull_and_after_the_handle_is_let_go(env):
    expert = drift_envs.make_expert(env)
    env.reset(seed=3)
    expert.reset()
    for _ in range(300):
        env.step(expert.act())
        if expert.holding() and env.task.door_opening(env.data) > 0.2:
            break
    assert expert.holding()
    fresh = drift_envs.make_expert(env)  # no memory: the bar is held, the door half open
    assert finish(env, fresh, 200)
    # Let go and back off (a learner's doing), close the door a little; the expert starts over.
    env.reset(seed=4)
    expert.reset()
    for _ in range(300):
        env.step(expert.act())
        if expert.holding():
            break
    tcp = env.tcp_pose()[0]
    for _ in range(30):
        env.step(
            reduced_action(env, tcp + np.array([0.0, -0.12, 0.05]), euler=(np.pi / 2, 0.0, 0.0))
        )
    assert not expert.holding()
    assert finish(env, expert, 460)
