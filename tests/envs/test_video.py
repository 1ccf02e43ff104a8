"""The episode video: a readable mp4 of side-by-side frames, one per capture."""

from __future__ import annotations

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
import pytest

from drift_envs.errors import InvalidArgumentError
from drift_envs.video import EpisodeVideo, side_by_side


def test_side_by_side_scales_the_viewpoint_to_the_overview():
    overview = np.full((48, 64, 3), 10, np.uint8)
    viewpoint = np.arange(16 * 16 * 3, dtype=np.uint8).reshape(16, 16, 3)
    frame = side_by_side(overview, viewpoint)
    assert frame.shape == (48, 64 + 48, 3)
    np.testing.assert_array_equal(frame[:, :64], overview)
    np.testing.assert_array_equal(frame[::3, 64::3], viewpoint)  # 3x, whole pixels


def test_episode_video_is_a_readable_mp4_with_one_frame_per_capture(tmp_path):
    env = gym.make(
        "DriftMVS-Microwave-v0", render_mode="rgb_array", render_width=96, render_height=64,
        width=32, height=32,
    )  # fmt: skip
    env.reset(seed=0)
    path = tmp_path / "videos" / "episode.mp4"
    firsts = []
    with EpisodeVideo(path, fps=25) as video:
        for t in range(17):
            video.capture(env)
            if t == 0:
                firsts = [env.render(), env.unwrapped.render_viewpoint()]
            env.step(env.action_space.sample())
    assert video.frames == 17
    frames = [frame for frame in imageio.get_reader(path)]  # not list(): its len() is inf
    assert len(frames) == 17
    assert frames[0].shape == (64, 96 + 64, 3)
    expected = side_by_side(*firsts).astype(int)
    assert np.abs(frames[0].astype(int) - expected).mean() < 8  # lossy, but the same picture
    assert frames[0].std() > 10
    no_render = gym.make("DriftMVS-Microwave-v0", obs_type="state")
    no_render.reset(seed=0)
    with (
        EpisodeVideo(tmp_path / "x.mp4") as bad,
        pytest.warns(UserWarning),
        pytest.raises(InvalidArgumentError, match="render_mode"),
    ):
        bad.capture(no_render)
    env.close()
