"""Recording real episodes: what the env showed is what the dataset returns, step by step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import drift_envs
from drift_envs.data import EpisodeDataset, EpisodeRecorder, flatten_observation
from drift_envs.errors import InvalidArgumentError
from drift_envs.visibility import IN_VIEW_PIXELS
from tests.data.synthetic import assert_episode_equal


@pytest.mark.parametrize("env_id", drift_envs.ENV_IDS)
def test_recorded_expert_episode_round_trips_through_the_dataset(tmp_path, env_id):
    kwargs = {"width": 32, "height": 24}
    env = gym.make(env_id, **kwargs)
    state_env = gym.make(env_id, obs_type="state")  # the same episode, state observations
    expert = drift_envs.make_expert(env)
    recorder = EpisodeRecorder(env)
    obs, _ = recorder.reset(seed=2)
    state_obs, _ = state_env.reset(seed=2)
    expert.reset()
    shown, states, labels, seen = [], [], [], []
    while not recorder.done and len(recorder) < 60:
        shown.append(flatten_observation(obs))
        states.append(state_obs)
        seen.append(env.unwrapped.visible_pixels())  # what image t shows, counted afresh
        label = expert.act()
        noisy = np.clip(label + 0.01, -1, 1).astype(np.float32)
        obs, *_ = recorder.step(noisy, label=label, is_expert_label=len(recorder) % 2 == 0)
        state_obs, *_ = state_env.step(noisy)
        labels.append(label)
    episode = recorder.episode(attrs={"seed": 2})
    assert len(episode) == 60 and episode.attrs["truncated"] is False
    assert set(episode.observations) == {"pixels/viewpoint", "agent_pos", "environment_state"}
    for t in range(60):  # observation t is the one action t was chosen from
        np.testing.assert_array_equal(
            episode.observations["pixels/viewpoint"][t], shown[t]["pixels/viewpoint"]
        )
        np.testing.assert_array_equal(episode.observations["agent_pos"][t], shown[t]["agent_pos"])
        np.testing.assert_array_equal(
            episode.observations["environment_state"][t], states[t]["environment_state"]
        )
    np.testing.assert_array_equal(episode.actions, np.array(labels))
    np.testing.assert_array_equal(episode.is_expert_label, np.arange(60) % 2 == 0)
    # The visibility counts of step t describe observation t (the reset's info, then each
    # step's): the counts change along the episode, so a shift by one step would show.
    assert set(episode.infos) == {"object_pixels", "target_pixels"}
    for key in episode.infos:
        np.testing.assert_array_equal(episode.infos[key], [counts[key] for counts in seen])
    assert np.count_nonzero(np.diff(episode.infos["object_pixels"])) > 10

    path = tmp_path / "demos.zarr"
    with EpisodeDataset.create(path, env_id=env_id, env_kwargs=kwargs) as dataset:
        dataset.append(episode)
    stored = EpisodeDataset.open(path)
    assert_episode_equal(stored[0].load(), episode.validated())
    assert stored.schema["info/object_pixels"] == {"shape": [], "dtype": "int64"}
    env.close()
    state_env.close()


def test_state_observations_record_no_counts_unless_visibility_is_on():
    """A state env counts no pixels (no info arrays recorded); with ``visibility=True`` it
    does: the reset's info and each step's but the last (which comes with the observation
    after the last action, one the episode does not store)."""
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state", max_episode_steps=5)
    recorder = EpisodeRecorder(env)
    recorder.reset(seed=0)
    while not recorder.done:
        recorder.step(np.zeros(10, np.float32))
    assert recorder.episode().infos == {}
    env = gym.make("DriftMVS-Occluded-v0", obs_type="state", visibility=True)
    expert = drift_envs.make_expert(env)
    recorder = EpisodeRecorder(env)
    _, info = recorder.reset(seed=1)
    expert.reset()
    infos = [info]
    for _ in range(40):
        infos.append(recorder.step(expert.act())[4])
    episode = recorder.episode()
    for key in ("object_pixels", "target_pixels"):
        np.testing.assert_array_equal(episode.infos[key], [i[key] for i in infos[:-1]])
    assert episode.infos["object_pixels"][0] < IN_VIEW_PIXELS <= episode.infos["object_pixels"][-1]


def test_recorder_refuses_misuse():
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state")
    recorder = EpisodeRecorder(env)
    with pytest.raises(InvalidArgumentError, match="reset"):
        recorder.step(np.zeros(10, np.float32))
    with pytest.raises(InvalidArgumentError, match="no steps"):
        recorder.reset(seed=0) and recorder.episode()
    recorder.env.unwrapped.task.place_cube(env.unwrapped.data, env.unwrapped.task.target_pos.copy())
    recorder.step(np.zeros(10, np.float32))  # the cube is on the target: success ends it
    assert recorder.done and recorder.episode().success
    with pytest.raises(InvalidArgumentError, match="ended"):
        recorder.step(np.zeros(10, np.float32))
    with pytest.raises(InvalidArgumentError, match="MVS environment"):
        EpisodeRecorder(gym.make("CartPole-v1"))
