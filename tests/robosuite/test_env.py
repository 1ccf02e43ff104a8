"""robosuite_drift's environments: Gymnasium's checker, seeding, the action's meaning (absolute
targets, a capped motion per step, quaternions on one side), observations and success."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from tests.robosuite.robosuite_helpers import require_robosuite

require_robosuite()

import robosuite_drift  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from robosuite_drift import env as rs_env  # noqa: E402
from robosuite_drift import rotations  # noqa: E402

pytestmark = [
    pytest.mark.robosuite,
    # Physical units (metres, a quaternion) are the action's point, not [-1, 1].
    pytest.mark.filterwarnings("ignore:.*symmetric and normalized space"),
]

TASKS = tuple(robosuite_drift.TASKS)


def make(task: str, **kwargs) -> gym.Env:
    return gym.make(robosuite_drift.TASKS[task], **kwargs)


def hold(env: gym.Env, gripper: float = -1.0) -> np.ndarray:
    """The action that keeps the gripper where it is."""
    base = env.unwrapped
    return np.concatenate([base.eef_pose()[0], base.eef_quat(), [gripper]]).astype(np.float32)


@pytest.fixture(params=TASKS)
def task(request) -> str:
    return request.param


def test_the_task_names_are_drift_experiments(task):
    from drift_experiments import tasks

    assert tasks.ROBOSUITE_TASKS == TASKS
    assert tasks.env_id(task) == robosuite_drift.TASKS[task]
    assert tasks.opening_index(task) == rs_env.GRIPPER == rs_env.AGENT_POS_LABELS.index("opening")


@pytest.mark.parametrize("obs_type", rs_env.OBS_TYPES)
def test_gymnasiums_checker_passes(task, obs_type):
    """check_env, and the observations' layout: the state vectors, or the agentview image."""
    env = make(task, obs_type=obs_type, render_mode="rgb_array", render_width=64,
               render_height=48)  # fmt: skip
    try:
        check_env(env.unwrapped, skip_render_check=False)
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs) and info == {"is_success": False}
        assert env.render().shape == (48, 64, 3)
        if obs_type == "pixels_agent_pos":
            image = obs["pixels"]["agentview"]
            assert image.shape == (84, 84, 3) and image.dtype == np.uint8
            assert image.std() > 10  # a picture, not a blank
            assert set(obs) == {"agent_pos", "pixels"}
        else:
            assert obs["environment_state"].shape == (rs_env.ENVIRONMENT_STATE_DIM,)
    finally:
        env.close()


def rollout(env: gym.Env, seed: int, steps: int) -> list[np.ndarray]:
    """Observations of ``steps`` expert steps from ``reset(seed=seed)``."""
    expert = robosuite_drift.make_expert(env)
    obs, _ = env.reset(seed=seed)
    expert.reset()
    seen = [np.concatenate([obs["agent_pos"], obs["environment_state"]])]
    for _ in range(steps):
        obs, *_ = env.step(expert.act())
        seen.append(np.concatenate([obs["agent_pos"], obs["environment_state"]]))
    return seen


def test_the_same_seed_gives_the_same_episode(task):
    env = make(task)
    try:
        first = rollout(env, 7, 20)
        rollout(env, 8, 5)  # another episode between the two
        again = rollout(env, 7, 20)
        other = rollout(env, 9, 0)
    finally:
        env.close()
    np.testing.assert_array_equal(np.stack(first), np.stack(again))
    assert not np.allclose(first[0][8:11], other[0][8:11])  # the object starts elsewhere


def test_a_fresh_env_with_the_seed_starts_the_same(task):
    """The seed alone decides the episode, not the env's history: a new env agrees."""
    envs = [make(task), make(task)]
    try:
        envs[0].reset(seed=1)
        starts = [env.reset(seed=3)[0]["environment_state"] for env in envs]
    finally:
        for env in envs:
            env.close()
    np.testing.assert_array_equal(starts[0], starts[1])


def test_a_far_target_is_approached_at_most_five_centimetres_a_step(task):
    env = make(task)
    try:
        env.reset(seed=0)
        base = env.unwrapped
        start = base.eef_pose()[0]
        action = hold(env)
        offset = np.array([0.3, 0.0, -0.1])  # far: several steps away
        action[:3] = start + offset
        for _ in range(3):
            before = base.eef_pose()[0]
            env.step(action)
            moved = base.eef_pose()[0] - before
            assert np.abs(moved).max() <= rs_env.MAX_STEP_M + 1e-3
        # Straight toward it: the motion is scaled down whole, not clipped per axis (which
        # would send it down at 45 degrees).
        moved = base.eef_pose()[0] - start
        cosine = moved @ offset / (np.linalg.norm(moved) * np.linalg.norm(offset))
        assert cosine > 0.97, (moved, cosine)
        # A target outside the workspace is clipped to it, not refused.
        action[:3] = [5.0, -5.0, 5.0]
        env.step(action)
    finally:
        env.close()


def test_holding_the_pose_keeps_it(task):
    env = make(task)
    try:
        env.reset(seed=2)
        base = env.unwrapped
        start, matrix = base.eef_pose()
        action = hold(env)
        for _ in range(10):
            env.step(action)
        position, now = base.eef_pose()
        assert np.linalg.norm(position - start) < 0.01
        assert np.linalg.norm(rotations.rotation_to(rotations.matrix_to_quat(matrix), now)) < 0.05
        # A zero quaternion keeps the current orientation too.
        action[3:7] = 0.0
        env.step(action)
        assert np.linalg.norm(rotations.rotation_to(base.eef_quat(), now)) < 0.05
    finally:
        env.close()


def test_the_rotation_helpers():
    quat = rotations.gripper_down(0.4)
    np.testing.assert_allclose(rotations.same_side(-quat, rotations.GRIPPER_DOWN), quat)
    assert rotations.scalar_positive(np.array([0.0, 0.0, 1.0, -0.1]))[3] > 0
    for yaw in np.linspace(-6.0, 6.0, 25):  # any turn, beyond half a turn too
        turned = rotations.gripper_down(yaw)
        assert np.dot(turned, rotations.GRIPPER_DOWN) > 0  # on the reference's side
        turn = rotations.yaw_of(turned) - rotations.yaw_of(rotations.GRIPPER_DOWN)
        assert np.cos(turn - yaw) == pytest.approx(1.0)  # the same angle, up to a full turn
    matrix = rotations.axis_of(rotations.GRIPPER_DOWN, 0), rotations.axis_of(quat, 2)
    np.testing.assert_allclose(matrix[0], [0.0, 1.0, 0.0], atol=1e-12)  # fingers close along y
    np.testing.assert_allclose(matrix[1], [0.0, 0.0, -1.0], atol=1e-12)  # pointing down
    # The rotation vector from one orientation to another turns the first into the second.
    start = rotations.GRIPPER_DOWN_MATRIX
    np.testing.assert_allclose(rotations.rotation_to(quat, start), [0.0, 0.0, 0.4], atol=1e-9)


def test_quaternions_are_on_one_side(task):
    env = make(task)
    try:
        for seed in range(8):  # the object's heading is drawn: both signs of w come up
            obs, _ = env.reset(seed=seed)
            quat = obs["agent_pos"][3:7]
            assert np.isclose(np.linalg.norm(quat), 1.0, atol=1e-5)
            assert np.dot(quat, rotations.GRIPPER_DOWN) > 0.9  # the gripper starts pointing down
            assert obs["environment_state"][6] >= 0.0  # the object's w
            # A target quaternion and its negative are the same rotation: the same motion.
            base = env.unwrapped
            target = rotations.gripper_down(0.3)
            _, matrix = base.eef_pose()
            np.testing.assert_allclose(
                rotations.rotation_to(target, matrix), rotations.rotation_to(-target, matrix),
                atol=1e-9,
            )  # fmt: skip
    finally:
        env.close()


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros(7), r"action must have shape \(8,\), got \(7,\)"),
        (np.full(8, np.nan), "non-finite entries: x=nan"),
    ],
)
def test_malformed_actions_are_refused_by_name(action, message):
    env = make("lift")
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match=message):
            env.unwrapped.step(action)
    finally:
        env.close()


def test_bad_arguments_are_refused_by_name():
    with pytest.raises(ValueError, match="obs_type must be one of"):
        rs_env.RobosuiteEnv("lift", obs_type="pixels")
    with pytest.raises(ValueError, match="task must be one of"):
        rs_env.RobosuiteEnv("stack")
    with pytest.raises(ValueError, match="render_camera must be one of"):
        rs_env.RobosuiteEnv("lift", render_camera="nowhere")
    with pytest.raises(ValueError, match="render_quality must be one of"):
        rs_env.RobosuiteEnv("lift", render_quality="best")
    with pytest.raises(TypeError, match="needs a robosuite_drift environment"):
        robosuite_drift.make_expert(gym.make("CartPole-v1"))


def test_success_is_robosuites_and_ends_the_episode():
    """Lift: a cube raised above robosuite's 4 cm is a success, which terminates."""
    env = make("lift")
    try:
        env.reset(seed=0)
        base = env.unwrapped
        model, data = base._model, base._data
        joint = model.body(base.object.root_body).jntadr[0]
        address = model.jnt_qposadr[joint]
        data.qpos[address + 2] += 0.2  # lift the cube by hand; it falls back while we step
        import mujoco

        mujoco.mj_forward(model, data)
        assert base.is_success() and bool(base.sim_env._check_success())
        _, reward, terminated, truncated, info = env.step(hold(env))
        assert info["is_success"] and terminated and not truncated and reward == 1.0
    finally:
        env.close()


def test_episodes_are_cut_at_500_steps():
    env = make("lift")
    try:
        assert env.spec.max_episode_steps == robosuite_drift.MAX_EPISODE_STEPS == 500
    finally:
        env.close()
