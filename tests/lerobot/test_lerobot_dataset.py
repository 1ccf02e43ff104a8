"""Our episode datasets exported through LeRobot's writer and read back with its loader."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from tests.lerobot.lerobot_helpers import require_lerobot

require_lerobot()

import torch  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

import drift_envs  # noqa: E402, F401
from drift_envs.data import Episode, EpisodeDataset, collect_expert_episodes  # noqa: E402
from drift_envs.data.lerobot import export_lerobot, lerobot_features  # noqa: E402
from drift_envs.errors import InvalidArgumentError  # noqa: E402

pytestmark = pytest.mark.lerobot


def _collect(path, episodes, obs_type="state", max_steps=None, **kwargs):
    env = gym.make(
        "DriftMVS-PickPlace-v0", obs_type=obs_type, max_episode_steps=max_steps, **kwargs
    )
    dataset = EpisodeDataset.create(
        path, env_id="DriftMVS-PickPlace-v0", env_kwargs={"obs_type": obs_type, **kwargs}
    )
    collect_expert_episodes(
        env, dataset, episodes, keep_failed=max_steps is not None, progress=False
    )
    env.close()
    return dataset


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return _collect(tmp_path_factory.mktemp("demos") / "demos.zarr", 2)


def test_state_demonstrations_read_back_with_the_same_actions_states_and_flags(demos, tmp_path):
    out = export_lerobot(demos, tmp_path / "ds", "local/pick_place")
    assert out.meta.total_episodes == 2
    loaded = LeRobotDataset("local/pick_place", root=tmp_path / "ds")
    assert loaded.num_frames == int(demos.lengths.sum())
    assert loaded.fps == 50
    assert loaded.meta.features["action"]["names"][0] == "tcp_x"
    index = 0
    for episode in demos:
        actions = episode.read("actions")
        state = episode.observation("agent_pos")
        env_state = episode.observation("environment_state")
        for t in (0, len(episode) // 2, len(episode) - 1):
            frame = loaded[index + t]
            assert int(frame["episode_index"]) == episode.index
            assert int(frame["frame_index"]) == t
            np.testing.assert_array_equal(frame["action"].numpy(), actions[t])
            np.testing.assert_array_equal(frame["observation.state"].numpy(), state[t])
            np.testing.assert_array_equal(
                frame["observation.environment_state"].numpy(), env_state[t]
            )
            assert bool(frame["intervention"]) is True  # every demonstration step is the expert's
            assert bool(frame["next.done"]) is (t == len(episode) - 1)
            assert bool(frame["next.success"]) is (episode.success and t == len(episode) - 1)
            assert frame["task"] == "pick up the green cube and put it on the red target"
        index += len(episode)


def test_dagger_data_marks_the_expert_labels_as_interventions(demos, tmp_path):
    episode = demos[0].load()
    labels = np.arange(len(episode)) % 3 == 0  # an online episode: some steps the expert's
    online = EpisodeDataset.create(
        tmp_path / "online.zarr", env_id=demos.env_id, env_kwargs=demos.env_kwargs
    )
    online.append(
        Episode(episode.observations, episode.actions, episode.rewards, labels, episode.success)
    )
    export_lerobot(online, tmp_path / "ds", "local/online")
    loaded = LeRobotDataset("local/online", root=tmp_path / "ds")
    got = torch.stack([loaded[t]["intervention"] for t in range(len(episode))]).reshape(-1)
    np.testing.assert_array_equal(got.numpy(), labels)


@pytest.mark.slow
def test_camera_images_export_as_video_and_decode_close_to_the_rendered_frames(tmp_path):
    demos = _collect(
        tmp_path / "pixels.zarr", 1, obs_type="pixels_agent_pos", max_steps=40, width=64, height=64
    )
    features = lerobot_features(demos)
    assert features["observation.images.viewpoint"]["dtype"] == "video"
    export_lerobot(demos, tmp_path / "ds", "local/pixels")
    loaded = LeRobotDataset("local/pixels", root=tmp_path / "ds", video_backend="pyav")
    assert list(loaded.meta.video_keys) == ["observation.images.viewpoint"]
    images = demos[0].observation("pixels/viewpoint")  # (T, H, W, 3) uint8
    for t in (0, 20, 39):
        frame = loaded[t]["observation.images.viewpoint"]  # (3, H, W) float in [0, 1]
        decoded = frame.permute(1, 2, 0).numpy() * 255.0
        error = np.abs(decoded - images[t]).mean()
        assert error < 4.0, error  # lossy video: a few grey levels of 255 on average (~3)
        neighbour = np.abs(decoded - images[(t + 10) % 40]).mean()  # 0.2 s away: 13 or more
        assert error < neighbour / 3, (error, neighbour)


def test_export_refuses_an_existing_folder_and_a_bare_name(demos, tmp_path):
    (tmp_path / "ds").mkdir()
    with pytest.raises(InvalidArgumentError, match="exists"):
        export_lerobot(demos, tmp_path / "ds", "local/x")
    with pytest.raises(InvalidArgumentError, match="repo_id"):
        export_lerobot(demos, tmp_path / "new", "no_slash")
