"""The episode video: a readable mp4 of labelled side-by-side frames, one per capture."""

from __future__ import annotations

import gymnasium as gym
import imageio.v2 as imageio
import mujoco
import numpy as np
import pytest

from drift_envs import scene
from drift_envs.errors import InvalidArgumentError
from drift_envs.video import OVERVIEW_SIZE, EpisodeVideo, side_by_side
from tests.envs.helpers import object_geom


def test_side_by_side_scales_the_viewpoint_to_the_overview():
    overview = np.full((48, 64, 3), 10, np.uint8)
    viewpoint = np.arange(16 * 16 * 3, dtype=np.uint8).reshape(16, 16, 3)
    frame = side_by_side(overview, viewpoint)
    assert frame.shape == (48, 64 + 48, 3)
    np.testing.assert_array_equal(frame[:, :64], overview)
    np.testing.assert_array_equal(frame[::3, 64::3], viewpoint)  # 3x, whole pixels


def test_labels_name_each_view_in_its_corner():
    rng = np.random.default_rng(0)
    overview = rng.integers(0, 256, (360, 480, 3), dtype=np.uint8)
    viewpoint = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
    plain = side_by_side(overview, viewpoint)
    frame = side_by_side(overview, viewpoint, ("overview", "arm camera"))
    assert frame.shape == plain.shape == (360, 480 + 3 * 96, 3)  # labels take no room
    box = 360 // 16
    np.testing.assert_array_equal(frame[box:], plain[box:])  # the pictures are untouched
    changed = np.any(frame != plain, axis=2)
    left, right = changed[:box, :480], changed[:box, 480:]
    # Each view's label starts at its left edge; "arm camera" is the longer one.
    assert left[:, :40].mean() > 0.5 and right[:, :40].mean() > 0.5
    assert right.any(axis=0).sum() > left.any(axis=0).sum() > 40
    assert not changed[:box, 250:480].any()  # a corner box, not a banner
    # The boxes hold lettering: light pixels on the dark box.
    assert (frame[:box, :480].min(axis=2) > 200).sum() > 30
    other = side_by_side(overview, viewpoint, ("left", "right"))
    assert np.any(other[:box] != frame[:box])


@pytest.mark.parametrize("env_id", ["DriftMVS-PickPlace-v0", "DriftMVS-Microwave-v0"])
def test_the_overview_shows_the_object_clearly(env_id):
    """The overview at the video's size: the cube (or handle) covers hundreds of pixels (the
    cube about 20 px across), not the 8 px of the old far framing."""
    env = gym.make(env_id, obs_type="state").unwrapped
    width, height = OVERVIEW_SIZE
    renderer = mujoco.Renderer(env.model, height=height, width=width)
    renderer.enable_segmentation_rendering()
    counts = []
    for seed in range(10):
        env.reset(seed=seed)
        renderer.update_scene(env.data, camera=scene.OVERVIEW_CAMERA)
        segmentation = renderer.render()
        is_geom = segmentation[:, :, 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        counts.append(np.count_nonzero(is_geom & (segmentation[:, :, 0] == object_geom(env))))
    assert min(counts) > 250, counts
    renderer.close()
    env.close()


def test_episode_video_is_a_readable_mp4_with_one_frame_per_capture(tmp_path):
    env = gym.make("DriftMVS-Microwave-v0", width=32, height=32)  # no render_mode needed
    env.reset(seed=0)
    path = tmp_path / "videos" / "episode.mp4"
    firsts = []
    with EpisodeVideo(path, fps=25) as video:
        for t in range(17):
            video.capture(env)
            if t == 0:
                base = env.unwrapped
                firsts = [base.render_camera("overview", *OVERVIEW_SIZE), base.render_viewpoint()]
            env.step(env.action_space.sample())
    assert video.frames == 17
    frames = [frame for frame in imageio.get_reader(path)]  # not list(): its len() is inf
    assert len(frames) == 17
    expected = side_by_side(*firsts, ("overview", "arm camera")).astype(int)
    assert frames[0].shape == expected.shape == (360, 480 + 11 * 32, 3)
    assert np.abs(frames[0].astype(int) - expected).mean() < 8  # lossy, but the same picture
    assert frames[0].std() > 10
    env.close()


def test_overview_size_none_takes_env_render_and_needs_a_render_mode(tmp_path):
    env = gym.make(
        "DriftMVS-PickPlace-v0", render_mode="rgb_array", render_width=96, render_height=64,
        width=32, height=32,
    )  # fmt: skip
    env.reset(seed=0)
    with EpisodeVideo(tmp_path / "a.mp4", overview_size=None, labels=None) as video:
        video.capture(env)
        first = side_by_side(env.render(), env.unwrapped.render_viewpoint()).astype(int)
    (frame,) = [frame for frame in imageio.get_reader(tmp_path / "a.mp4")]
    assert frame.shape == (64, 96 + 64, 3)
    assert np.abs(frame.astype(int) - first).mean() < 8
    no_render = gym.make("DriftMVS-Microwave-v0", obs_type="state")
    no_render.reset(seed=0)
    with (
        EpisodeVideo(tmp_path / "x.mp4", overview_size=None) as bad,
        pytest.warns(UserWarning),
        pytest.raises(InvalidArgumentError, match="render_mode"),
    ):
        bad.capture(no_render)
    with (
        EpisodeVideo(tmp_path / "y.mp4") as other,
        pytest.raises(InvalidArgumentError, match="MVS environment"),
    ):
        other.capture(gym.make("CartPole-v1"))
    for kwargs, name in [({"overview_size": (0, 10)}, "overview_size"), ({"fps": 0}, "fps")]:
        with pytest.raises(InvalidArgumentError, match=name):
            EpisodeVideo(tmp_path / "z.mp4", **kwargs)
    env.close()
