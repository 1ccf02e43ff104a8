"""DriftMVS-Occluded-v0: the wall hides the cube from the start viewpoint, a moved camera sees
it, the IK keeps the arms off the wall, and the expert looks before it grasps.

"In view" is at least :data:`IN_VIEW` pixels of the cube in ``info["object_pixels"]`` (the
segmentation pass of the 96 x 96 ``viewpoint`` image, occlusion counted).
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import drift_envs
from drift_envs.errors import InvalidActionError, InvalidArgumentError, UnknownKeywordError
from drift_envs.experts.occluded import OccludedExpert
from drift_envs.ik.collisions import group_pairs, obstacle_geoms, obstacle_groups
from drift_envs.mvs_env import MVSEnv
from drift_envs.tasks.occluded import OccludedEnv, OccludedTask
from drift_envs.tasks.pick_place import PickPlaceEnv
from drift_envs.visibility import IN_VIEW_PIXELS
from tests.envs.helpers import (
    IK_BACKENDS,
    expert_success_rate,
    finish,
    hold_action,
    reduced_action,
)

ENV_ID = "DriftMVS-Occluded-v0"
IN_VIEW = IN_VIEW_PIXELS
# Steps the expert may take to bring the cube into view (its camera starts behind the wall).
LOOK_STEPS = 30


def _env(ik_backend: str = "mink", **kwargs) -> OccludedEnv:
    if ik_backend == "placo":
        pytest.importorskip("placo")
    kwargs.setdefault("obs_type", "state")
    kwargs.setdefault("visibility", True)
    return gym.make(ENV_ID, ik_backend=ik_backend, **kwargs).unwrapped


def _pixels_at_reset(env: MVSEnv, seeds: range) -> np.ndarray:
    return np.array([env.reset(seed=seed)[1]["object_pixels"] for seed in seeds])


def _expert_episode(env: MVSEnv, expert, seed: int) -> tuple[bool, np.ndarray]:
    """Success and the cube's pixel count at reset and after every step."""
    _, info = env.reset(seed=seed)
    expert.reset()
    counts = [info["object_pixels"]]
    for _ in range(500):
        _, _, terminated, truncated, info = env.step(expert.act())
        counts.append(info["object_pixels"])
        if terminated or truncated:
            break
    return bool(info["is_success"]), np.array(counts)


# ------------------------------------------------------------------------ the API


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")
@pytest.mark.parametrize("obs_type", ["pixels_agent_pos", "state"])
def test_check_env_passes(obs_type):
    env = gym.make(ENV_ID, obs_type=obs_type, render_mode="rgb_array", render_width=64,
                   render_height=48)  # fmt: skip
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_spaces_are_pick_and_places():
    env = _env()
    reference = PickPlaceEnv(obs_type="state")
    assert env.action_space == reference.action_space == gym.spaces.Box(-1, 1, (10,), np.float32)
    assert env.action_layout == reference.action_layout
    assert env.observation_space == reference.observation_space
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["environment_state"].shape == (16,)
    assert set(info) == {"is_success", "object_pixels", "target_pixels"}
    pixels = gym.make(ENV_ID)
    obs, _ = pixels.reset(seed=0)
    assert obs["pixels"]["viewpoint"].shape == (96, 96, 3)
    assert obs["agent_pos"].shape == (10,)
    reference.close()
    env.close()
    pixels.close()


def test_registered_with_its_task_expert_and_instruction():
    assert drift_envs.TASKS["occluded"] == ENV_ID and ENV_ID in drift_envs.ENV_IDS
    assert gym.spec(ENV_ID).max_episode_steps == drift_envs.MAX_EPISODE_STEPS
    env = _env()
    assert isinstance(env.task, OccludedTask)
    assert type(drift_envs.make_expert(env)) is OccludedExpert
    assert "cube" in env.task.instruction and "wall" in env.task.instruction
    assert env.task.object_geoms == ("cube",) and env.task.target_geoms == ("target",)
    env.close()


def test_the_docstring_names_every_keyword():
    arguments = OccludedEnv.__doc__.split("## Arguments")[1].split("##")[0]
    for keyword in MVSEnv.keywords():
        assert f"``{keyword}``" in arguments, keyword


def test_same_seed_same_trajectory_and_seeds_differ():
    env = _env()
    expert = drift_envs.make_expert(env)

    def rollout(seed: int) -> np.ndarray:
        obs, _ = env.reset(seed=seed)
        expert.reset()
        states = [obs["environment_state"]]
        for _ in range(40):
            obs, *_ = env.step(expert.act())
            states.append(np.concatenate([obs["agent_pos"], obs["environment_state"]]))
        return np.concatenate(states)

    first = rollout(3)
    np.testing.assert_array_equal(first, rollout(3))
    assert not np.allclose(first[:3], rollout(4)[:3])  # another cube position
    env.close()


def test_cube_starts_behind_the_wall_in_its_region():
    env = _env()
    wall = env.model.geom("screen")
    wall_far_face = wall.pos[1] + wall.size[1]
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        cube = obs["environment_state"][:3]
        assert 0.35 <= cube[0] <= 0.55 and 0.11 <= cube[1] <= 0.19, (seed, cube)
        assert cube[1] - 0.025 * np.sqrt(2) > wall_far_face  # on the far side, turned or not
        assert np.linalg.norm(cube[:2] - env.task.target_pos[:2]) >= 0.15
    env.close()


@pytest.mark.parametrize(
    ("kwargs", "error", "named"),
    [
        ({"obs_type": "image"}, InvalidArgumentError, "obs_type"),
        ({"ik_backend": "mystery"}, InvalidArgumentError, "ik_backend"),
        ({"width": 0}, InvalidArgumentError, "width"),
        ({"visibility": "yes"}, InvalidArgumentError, "visibility"),
        ({"wall_height": 0.3}, UnknownKeywordError, "wall_height"),
    ],
)
def test_bad_arguments_name_the_argument(kwargs, error, named):
    with pytest.raises(error, match=named):
        gym.make(ENV_ID, **kwargs)


def test_bad_actions_are_refused():
    env = _env()
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match="shape"):
        env.step(np.zeros(9, dtype=np.float32))
    with pytest.raises(InvalidActionError, match="camera"):
        action = hold_action(env)
        action[7] = np.nan
        env.step(action)
    env.close()


# ------------------------------------------------------------------ the viewpoint


def test_the_first_image_hides_the_cube_on_seeds_0_to_19():
    counts = _pixels_at_reset(_env(), range(20))
    assert np.count_nonzero(counts >= IN_VIEW) <= 2, counts


@pytest.mark.slow
def test_the_first_image_hides_the_cube_on_90_of_seeds_0_to_99():
    counts = _pixels_at_reset(_env(), range(100))
    shown = int(np.count_nonzero(counts >= IN_VIEW))
    print(f"{ENV_ID}: cube in the first image on {shown}/100 seeds, most {counts.max()} px")
    assert shown <= 10


def test_a_camera_on_the_far_side_sees_the_cube():
    """Holding the gripper above the wall and moving the camera over the cube's side: the
    wall, not the image size or the look-at rule, is what hid the cube."""
    env = _env()
    for seed in range(5):
        env.reset(seed=seed)
        tcp = env.tcp_pose()[0]
        cube = env.task.cube_pos(env.data)
        action = reduced_action(env, tcp, camera=np.array([0.75, cube[1], 0.65]))
        for _ in range(60):
            _, _, _, _, info = env.step(action)
        assert info["object_pixels"] >= IN_VIEW, (seed, info["object_pixels"])
    env.close()


# ---------------------------------------------------------------- the wall and the IK


def test_the_wall_is_in_the_ik_model_and_its_collision_pairs():
    env = _env()
    wall = env.robot_model.geom("screen").id
    assert obstacle_geoms(env.robot_model) == (wall,)
    (group,) = obstacle_groups(env.robot_model)
    pairs = group_pairs(env.robot_model, group)
    tcp_body = env.robot_model.site("gripper_arm/tcp").bodyid
    assert any(env.robot_model.geom_bodyid[a] == tcp_body for a, _ in pairs)
    assert all(b == wall for _, b in pairs)
    # Pick and place has no obstacles: its IK is unchanged.
    assert obstacle_groups(PickPlaceEnv(obs_type="state").robot_model) == ()
    env.close()


@pytest.mark.parametrize("ik_backend", IK_BACKENDS)
def test_the_ik_keeps_the_gripper_off_the_wall(ik_backend):
    """Asked to put the TCP inside the wall, both backends stop short of it."""
    env = _env(ik_backend)
    env.reset(seed=0)
    wall = env.model.geom("screen").id
    gripper = [
        g for g in range(env.model.ngeom)
        if env.model.body(env.model.geom_bodyid[g]).name.startswith("gripper_arm/")
        and env.model.geom_contype[g]
    ]  # fmt: skip
    into_the_wall = reduced_action(env, np.array([0.5, 0.0, 0.15]))
    closest = np.inf
    for _ in range(80):
        env.step(into_the_wall)
        for g in gripper:
            closest = min(closest, mujoco.mj_geomDistance(env.model, env.data, g, wall, 0.1, None))
    assert closest > 0.01, closest
    env.close()


# ------------------------------------------------------------------------ the expert


def test_the_expert_looks_then_succeeds_on_seeds_0_to_2():
    env = _env()
    expert = drift_envs.make_expert(env)
    for seed in range(3):
        success, counts = _expert_episode(env, expert, seed)
        assert success, seed
        assert counts[0] < IN_VIEW  # hidden at first ...
        assert np.mean(counts[LOOK_STEPS + 1 :] >= IN_VIEW) >= 0.9, (seed, counts)  # ... then seen
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("ik_backend", IK_BACKENDS)
def test_the_expert_succeeds_on_95_of_seeds_0_to_99_with_the_cube_in_view(ik_backend):
    env = _env(ik_backend)
    expert = drift_envs.make_expert(env)
    successes, seen, steps = 0, 0, 0
    for seed in range(100):
        success, counts = _expert_episode(env, expert, seed)
        successes += success
        after = counts[LOOK_STEPS + 1 :]
        seen += int(np.count_nonzero(after >= IN_VIEW))
        steps += after.size
    print(f"{ENV_ID} ({ik_backend}): expert success {successes}/100, cube in view on "
          f"{seen / steps:.3f} of the steps after the first {LOOK_STEPS}")  # fmt: skip
    assert successes >= 95
    assert seen / steps >= 0.9
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("action_space", ["ee", "joint"])
def test_the_expert_acts_in_the_other_action_spaces(action_space):
    assert expert_success_rate(ENV_ID, action_space, range(100, 110)) >= 0.9


def test_the_expert_acts_after_a_learner_wandered_off():
    """Random actions first (gripper and camera anywhere, on either side of the wall)."""
    env = _env()
    expert = drift_envs.make_expert(env)
    for seed in range(4):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        action = rng.uniform(-1, 1, 10)
        action[2] = rng.uniform(-0.3, 1.0)
        for _ in range(40):
            env.step(action.astype(np.float32))
        expert.reset()
        assert finish(env, expert, 460), seed
    env.close()


def test_the_expert_carries_a_cube_left_in_front_of_the_wall_over_it():
    env = _env()
    expert = drift_envs.make_expert(env)
    env.reset(seed=0)
    env.task.place_cube(env.data, np.array([0.50, -0.15, 0.025]), yaw=0.3)
    mujoco.mj_forward(env.model, env.data)
    expert.reset()
    heights = []
    for _ in range(500):
        _, _, terminated, _, _ = env.step(expert.act())
        heights.append(env.task.cube_pos(env.data)[2])
        if terminated:
            break
    assert terminated
    wall_top = env.model.geom("screen").pos[2] + env.model.geom("screen").size[2]
    assert max(heights) - 0.025 > wall_top  # it went over, not through
    env.close()
