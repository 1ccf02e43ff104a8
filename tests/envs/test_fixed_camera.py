"""``camera="fixed"``: the camera stays where it starts whatever the action asks, in every
action space, while an active camera follows the action."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import drift_envs
from drift_envs import InvalidArgumentError

FIXED_TRAVEL = 0.005  # m: how far the IK's tracking lets a held camera stray


def _camera_travel(env: gym.Env, steps: int, action: np.ndarray | None = None) -> float:
    """The farthest the measured camera gets from where it started, the expert acting (or
    ``action`` repeated)."""
    base = env.unwrapped
    expert = drift_envs.make_expert(env)
    env.reset(seed=0)
    expert.reset()
    start, travel = base.camera_pose()[0], 0.0
    for _ in range(steps):
        env.step(expert.act() if action is None else action)
        travel = max(travel, float(np.linalg.norm(base.camera_pose()[0] - start)))
    return travel


@pytest.mark.parametrize("action_space", ["reduced_ee", "ee", "joint"])
def test_a_fixed_camera_stays_where_an_active_one_moves(action_space):
    kwargs = {"obs_type": "state", "action_space": action_space}
    active = gym.make("DriftMVS-Occluded-v0", **kwargs)
    fixed = gym.make("DriftMVS-Occluded-v0", camera="fixed", **kwargs)
    assert _camera_travel(active, 60) > 0.1  # the expert moves the camera to see the cube
    assert _camera_travel(fixed, 60) < FIXED_TRAVEL
    active.close()
    fixed.close()


def test_a_fixed_camera_ignores_even_an_extreme_camera_action():
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state", camera="fixed")
    base = env.unwrapped
    env.reset(seed=0)
    hold = base.action_layout.to_normalised(base.agent_pos_physical()).astype(np.float32)
    hold[6:9] = [1.0, 1.0, 1.0]  # the camera's far corner
    assert _camera_travel(env, 40, hold) < FIXED_TRAVEL
    env.close()


def test_the_fixed_camera_still_looks_at_the_tcp_and_the_expert_succeeds():
    env = gym.make("DriftMVS-PickPlace-v0", camera="fixed", width=64, height=64)
    base = env.unwrapped
    expert = drift_envs.make_expert(env)
    _, info = env.reset(seed=2)
    expert.reset()
    terminated = truncated = False
    while not (terminated or truncated):  # gym.make's TimeLimit truncates at 500 steps
        _, _, terminated, truncated, info = env.step(expert.act())
    assert info["is_success"], "the expert did not succeed"
    tcp, _ = base.tcp_pose()
    camera, rot = base.camera_pose()
    forward = -rot[:, 2]  # a MuJoCo camera looks along its -z axis
    to_tcp = (tcp - camera) / np.linalg.norm(tcp - camera)
    assert float(forward @ to_tcp) > np.cos(np.radians(3.0))  # still pointed at the TCP
    env.close()


def test_bad_camera_values_are_refused():
    with pytest.raises(InvalidArgumentError, match="camera must be one of"):
        gym.make("DriftMVS-PickPlace-v0", camera="frozen")
