"""The Gymnasium API: spaces, seeding, resets, bad input, instability, rendering."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import drift_envs
from drift_envs.errors import (
    InvalidActionError,
    InvalidArgumentError,
    SimulationUnstableError,
    UnknownKeywordError,
)
from drift_envs.mvs_env import MVSEnv
from drift_envs.tasks.pick_place import PickPlaceEnv
from tests.envs.helpers import hold_action, pad_centroids, reduced_action

OBS_TYPES = ("pixels_agent_pos", "pixels", "state")
ACTION_SPACES = ("reduced_ee", "ee", "joint")


# agent_pos and environment_state are unbounded Boxes (a measured pose can leave the action
# bounds), which check_env merely remarks on.
@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")
@pytest.mark.parametrize("obs_type", OBS_TYPES)
@pytest.mark.parametrize("action_space", ACTION_SPACES)
@pytest.mark.parametrize("env_id", drift_envs.ENV_IDS)
def test_check_env_passes(env_id, obs_type, action_space):
    env = gym.make(
        env_id,
        obs_type=obs_type,
        action_space=action_space,
        render_mode="rgb_array",
        render_width=64,
        render_height=48,
    )
    check_env(env.unwrapped, skip_render_check=False)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == ({"reduced_ee": 10, "ee": 13, "joint": 17}[action_space],)
    env.close()


def test_observation_layout():
    env = gym.make("DriftMVS-PickPlace-v0", width=80, height=60)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"pixels", "agent_pos"}
    assert set(obs["pixels"]) == {"viewpoint"}
    assert obs["pixels"]["viewpoint"].shape == (60, 80, 3)
    assert obs["pixels"]["viewpoint"].dtype == np.uint8
    assert obs["agent_pos"].shape == (10,) and obs["agent_pos"].dtype == np.float32
    assert set(info) == {"is_success", "object_pixels", "target_pixels"}
    assert info["is_success"] is False
    env.close()
    state = gym.make("DriftMVS-PickPlace-v0", obs_type="state")
    obs, _ = state.reset(seed=0)
    assert set(obs) == {"agent_pos", "environment_state"}
    assert obs["environment_state"].shape == (16,)
    es, tcp = obs["environment_state"], state.unwrapped.tcp_pose()[0]
    np.testing.assert_allclose(es[10:13], es[0:3] - tcp, atol=1e-6)  # cube minus TCP
    np.testing.assert_allclose(es[13:16], es[7:10] - es[0:3], atol=1e-6)  # target minus cube
    state.close()


def test_make_without_importing_the_package_first():
    code = (
        "import gymnasium as gym, sys\n"
        "assert 'drift_envs' not in sys.modules\n"
        "env = gym.make('drift_envs:DriftMVS-PickPlace-v0', obs_type='state')\n"
        "obs, _ = env.reset(seed=0)\n"
        "print(env.spec.max_episode_steps, obs['agent_pos'].shape)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.split() == ["500", "(10,)"]


def _rollout(seed: int, steps: int = 25, obs_type: str = "pixels_agent_pos") -> list:
    env = gym.make("DriftMVS-PickPlace-v0", obs_type=obs_type)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    trajectory = [obs]
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-1, 1, 10).astype(np.float32))
        trajectory.append(obs)
    env.close()
    return trajectory


def _flatten(obs: dict) -> np.ndarray:
    parts = []
    for key in sorted(obs):
        value = obs[key]
        parts.append(_flatten(value) if isinstance(value, dict) else value.ravel().astype(float))
    return np.concatenate(parts)


def test_same_seed_gives_identical_trajectories():
    a, b = _rollout(7), _rollout(7)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(_flatten(x), _flatten(y))
    c = _rollout(8, steps=0, obs_type="state")
    d = _rollout(7, steps=0, obs_type="state")
    assert not np.allclose(c[0]["environment_state"][:3], d[0]["environment_state"][:3])


def test_cube_start_follows_the_documented_distribution():
    env = PickPlaceEnv(obs_type="state")
    starts = []
    for seed in range(200):
        obs, _ = env.reset(seed=seed)
        starts.append(obs["environment_state"][:3])
    starts = np.array(starts)
    target = env.task.target_pos
    assert np.all((starts[:, 0] >= 0.35) & (starts[:, 0] <= 0.55))
    assert np.all((starts[:, 1] >= -0.10) & (starts[:, 1] <= 0.05))
    assert np.all(np.linalg.norm(starts[:, :2] - target[:2], axis=1) >= 0.15)
    np.testing.assert_allclose(starts[:, 2], 0.025, atol=1e-6)
    assert starts[:, 0].std() > 0.04 and starts[:, 1].std() > 0.02  # spread, not one point
    env.close()


def test_first_observation_shows_the_reset_state():
    env = PickPlaceEnv(obs_type="pixels_agent_pos")
    obs, _ = env.reset(seed=3)
    start = env.task.start_targets()
    agent = env.action_layout.to_physical(obs["agent_pos"])
    np.testing.assert_allclose(agent[:3], start.tcp_pos, atol=1e-3)  # not qpos0's pose
    np.testing.assert_allclose(agent[6:9], start.camera_pos, atol=1e-3)
    assert agent[9] == pytest.approx(start.opening, abs=1e-4)
    first = obs["pixels"]["viewpoint"].astype(int)
    # The image is of that state: one step of holding still hardly changes it ...
    obs2, *_ = env.step(hold_action(env))
    assert np.abs(obs2["pixels"]["viewpoint"].astype(int) - first).mean() < 2.0
    # ... while the model's default configuration (arms straight) looks entirely different.
    env.data.qpos[:] = env.model.qpos0
    mujoco.mj_forward(env.model, env.data)
    default = env.render_viewpoint().astype(int)
    assert np.abs(default - first).mean() > 20.0
    env.close()


def test_truncated_after_500_steps_and_info_reports_success():
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state")
    env.reset(seed=0)
    hold = hold_action(env.unwrapped)
    for t in range(500):
        _, reward, terminated, truncated, info = env.step(hold)
        assert reward == 0.0 and not terminated and info["is_success"] is False
        assert truncated == (t == 499)
    env.close()


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.full(10, np.nan, dtype=np.float32), "non-finite entries: tcp_x=nan"),
        (np.array([0.0] * 9 + [np.inf]), "opening=inf"),
        (np.zeros(9), r"shape \(10,\), got \(9,\)"),
        (np.zeros((1, 10)), r"got \(1, 10\)"),
        (np.array(["a"] * 10), "real numbers"),
        (np.zeros(10, dtype=bool), "real numbers"),
        ([None] * 10, "real numbers"),
        (np.zeros(10, dtype=complex), "real numbers"),
    ],
)
def test_bad_actions_raise_value_errors_naming_the_problem(state_env, action, message):
    state_env.reset(seed=0)
    with pytest.raises(ValueError, match=message) as info:
        state_env.step(action)
    assert isinstance(info.value, InvalidActionError)
    state_env.step(np.zeros(10))  # the env is unharmed


def test_out_of_range_actions_are_clipped():
    def final(action: np.ndarray) -> np.ndarray:
        env = PickPlaceEnv(obs_type="state")
        env.reset(seed=0)
        for _ in range(5):
            obs, *_ = env.step(action)
        env.close()
        return _flatten(obs)

    big = np.array([5.0, -3.0, 0.2, 0.0, 0.0, 0.0, 0.1, -0.2, 0.3, 7.0])
    np.testing.assert_array_equal(final(big), final(np.clip(big, -1, 1)))


@pytest.mark.parametrize(
    ("kwargs", "keyword"),
    [
        ({"obs_type": "rgb"}, "obs_type"),
        ({"action_space": "cartesian"}, "action_space"),
        ({"width": 0}, "width"),
        ({"height": 9.5}, "height"),
        ({"render_mode": "human"}, "render_mode"),
        ({"render_quality": "ugly"}, "render_quality"),
        ({"reward_type": "shaped"}, "reward_type"),
        ({"ik_backend": "mystery"}, "ik_backend"),
        ({"look_at_offset": (0, 0, np.nan)}, "look_at_offset"),
    ],
)
def test_bad_keywords_are_rejected(kwargs, keyword):
    with pytest.raises(InvalidArgumentError, match=keyword):
        PickPlaceEnv(obs_type=kwargs.pop("obs_type", "state"), **kwargs)


@pytest.mark.parametrize("env_id", drift_envs.ENV_IDS)
def test_an_unknown_keyword_is_named_and_the_valid_ones_listed(env_id):
    with pytest.raises(TypeError, match="'foo'") as info:
        gym.make(env_id, foo=1)
    assert isinstance(info.value, UnknownKeywordError) and isinstance(info.value, ValueError)
    message = str(info.value)
    valid = message.split("the valid keywords are (")[1].split(")")[0].split(", ")
    assert valid == sorted(valid) == list(MVSEnv.keywords())
    assert {"obs_type", "action_space", "width", "ik_backend", "look_at_offset"} <= set(valid)
    with pytest.raises(UnknownKeywordError, match="'obstype' \\(did you mean 'obs_type'\\?\\)"):
        gym.make(env_id, obstype="state")
    # An abbreviation of exactly one keyword names it too.
    with pytest.raises(UnknownKeywordError, match="'obs' \\(did you mean 'obs_type'\\?\\)"):
        gym.make(env_id, obs="state")
    with pytest.raises(UnknownKeywordError, match="'xyz'") as info:
        gym.make(env_id, xyz=1)  # nothing close: no guess
    assert "did you mean" not in str(info.value)


def test_the_docstring_table_lists_every_keyword():
    table = PickPlaceEnv.__doc__.split("## Arguments")[1].split("##")[0]
    rows = [line.strip() for line in table.splitlines() if line.strip().startswith("|")][2:]
    documented = {name.strip() for row in rows for name in row.split("|")[1].split(",")}
    assert documented == set(MVSEnv.keywords())


def test_instability_raises_and_is_never_reset_silently(state_env):
    env = state_env
    env.reset(seed=0)
    env.step(np.zeros(10))
    env.data.qvel[:] = 1e11  # beyond MuJoCo's limit: it warns (and would reset the data)
    with pytest.raises(SimulationUnstableError, match="mjWARN_BADQVEL"):
        env.step(np.zeros(10))
    with pytest.raises(SimulationUnstableError, match="call reset"):
        env.step(np.zeros(10))  # refuses to go on as if nothing happened
    obs, _ = env.reset(seed=0)
    env.step(np.zeros(10))
    assert np.all(np.isfinite(obs["agent_pos"]))


def test_rewards():
    sparse = PickPlaceEnv(obs_type="state")
    dense = PickPlaceEnv(obs_type="state", reward_type="dense")
    for env in (sparse, dense):
        env.reset(seed=0)
    _, r_sparse, *_ = sparse.step(hold_action(sparse))
    _, r_dense, *_ = dense.step(hold_action(dense))
    assert r_sparse == 0.0
    assert 0.0 < r_dense < 1.0
    # Put the cube on the target: success, reward 1.0, terminated.
    for env in (sparse, dense):
        env.task.place_cube(env.data, env.task.target_pos.copy())
        _, reward, terminated, _, info = env.step(hold_action(env))
        assert reward == 1.0 and terminated and info["is_success"]
        env.close()


def test_render_gives_the_overview_and_quality_keyword_changes_it():
    fast = gym.make("DriftMVS-PickPlace-v0", obs_type="state", render_mode="rgb_array")
    pretty = gym.make(
        "DriftMVS-PickPlace-v0", obs_type="state", render_mode="rgb_array", render_quality="pretty"
    )
    fast.reset(seed=0)
    pretty.reset(seed=0)
    a, b = fast.render(), pretty.render()
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8
    assert a.std() > 10  # a real picture, not a blank buffer
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 1.0  # shadows and antialiasing
    none = gym.make("DriftMVS-PickPlace-v0", obs_type="state")
    none.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert none.unwrapped.render() is None
    for env in (fast, pretty, none):
        env.close()


def test_rendered_viewpoint_centres_the_fingertips():
    """In the rendered image (segmentation pass) the two finger pads straddle the centre."""
    env = PickPlaceEnv(obs_type="state")
    env.reset(seed=0)
    renderer = mujoco.Renderer(env.model, height=192, width=192)
    renderer.enable_segmentation_rendering()
    for target in ([0.3, 0.0, 0.3], [0.5, -0.1, 0.12], [0.45, 0.1, 0.2]):
        for _ in range(50):
            env.step(reduced_action(env, np.array(target)))
        pads = pad_centroids(env, renderer)
        assert all(count > 20 for count, _ in pads)  # both pads are in view
        middle = np.mean([centroid for _, centroid in pads], axis=0)
        # Pixel centres run from 0 to 191: the optical axis passes through (95.5, 95.5).
        assert np.linalg.norm(middle - 95.5) < 4.0
    renderer.close()
    env.close()


def test_registered_ids_and_version():
    assert "DriftMVS-PickPlace-v0" in gym.registry
    assert drift_envs.ENV_IDS == (
        "DriftMVS-PickPlace-v0",
        "DriftMVS-Microwave-v0",
        "DriftMVS-Occluded-v0",
    )
    for env_id in drift_envs.ENV_IDS:
        assert env_id in gym.registry
        assert gym.spec(env_id).max_episode_steps == 500
