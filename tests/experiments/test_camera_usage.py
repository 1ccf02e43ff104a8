"""The camera-usage report: camera travel counted for whoever acted, in metres, and what the
camera showed of the object and the target where the dataset recorded it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import drift_envs
from drift_envs.data import Episode, EpisodeDataset, EpisodeRecorder
from drift_envs.spaces import AGENT_POS
from drift_envs.visibility import IN_VIEW_PIXELS
from drift_experiments.camera_usage import CameraUsageSettings, camera_usage

STEPS = 21


def _normalised(camera_m: np.ndarray) -> np.ndarray:
    low, high = AGENT_POS.low[6:9], AGENT_POS.high[6:9]
    return 2.0 * (camera_m - low) / (high - low) - 1.0


def test_travel_is_split_by_controller_and_in_metres(tmp_path):
    """The learner acts on steps 0-9 and moves the camera 1 cm along x per step; the expert
    acts on steps 10-20 and moves it 2 mm along z on every other step."""
    camera = np.tile([0.6, 0.0, 0.5], (STEPS, 1))
    for t in range(1, STEPS):
        camera[t] = camera[t - 1]
        if t <= 10:
            camera[t, 0] += 0.01  # the move from t - 1 (learner, t - 1 <= 9)
        elif t % 2 == 0:
            camera[t, 2] += 0.002
    agent_pos = np.zeros((STEPS, 10), dtype=np.float32)
    agent_pos[:, 6:9] = _normalised(camera)
    labels = np.arange(STEPS) >= 10
    episode = Episode(
        observations={"agent_pos": agent_pos},
        actions=np.zeros((STEPS, 10), dtype=np.float32),
        rewards=np.zeros(STEPS),
        is_expert_label=labels,
        success=True,
        attrs={"gate_checks": 7, "fired_by_cosine": 1, "fired_by_distance": 2},
    )
    run = tmp_path / "run"
    with EpisodeDataset.create(run / "online.zarr", env_id="DriftMVS-PickPlace-v0") as data:
        data.append(episode)
        data.append(episode)
    report = camera_usage(CameraUsageSettings(run=str(run)))["online"]
    learner, expert = report["learner"], report["expert"]
    assert learner["steps"] == 20 and expert["steps"] == 20  # 10 moves each, two episodes
    assert learner["travel_m_per_100_steps"] == pytest.approx(1.0, rel=1e-5)  # 1 cm a step
    assert expert["travel_m_per_100_steps"] == pytest.approx(0.1, rel=1e-4)  # 5 x 2 mm / 10
    assert learner["moving_share"] == 1.0 and expert["moving_share"] == 0.5
    # The learner's steps 0-9 are 0 .. 9 cm from the start; the expert's 10 .. 14 mm further.
    assert learner["mean_distance_from_start_m"] == pytest.approx(0.045, rel=1e-4)
    assert expert["mean_distance_from_start_m"] > 0.1
    assert report["gate"] == {
        "episodes": 2, "gate_checks": 14, "fired_by_cosine": 2, "fired_by_distance": 4
    }  # fmt: skip
    for figures in (learner, expert):  # no pixel counts recorded: no visibility figures
        assert not any("in_view" in key or "pixels" in key for key in figures)


def test_visibility_of_a_recorded_run_is_split_by_controller(tmp_path, capsys):
    """A real episode of the occluded task at 96 x 96 pixels, the expert driving: the first
    20 steps are attributed to the learner (the cube behind the wall for most of them), the
    rest to the expert. The figures are those of counts made afresh at every step."""
    env = gym.make("DriftMVS-Occluded-v0", obs_type="pixels_agent_pos", max_episode_steps=60)
    expert = drift_envs.make_expert(env)
    recorder = EpisodeRecorder(env)
    recorder.reset(seed=0)
    expert.reset()
    counts = []
    while not recorder.done:
        counts.append(env.unwrapped.visible_pixels())
        recorder.step(expert.act(), is_expert_label=len(recorder) >= 20)
    env.close()
    run = tmp_path / "run"
    with EpisodeDataset.create(run / "online.zarr", env_id="DriftMVS-Occluded-v0") as data:
        data.append(recorder.episode())
    settings = CameraUsageSettings(run=str(run), demos=str(run / "online.zarr"))
    report = camera_usage(settings)
    labels = np.arange(60) >= 20
    for who, mine in (("learner", ~labels), ("expert", labels)):
        figures = report["online"][who]
        for what in ("object", "target"):
            pixels = np.array([c[f"{what}_pixels"] for c in counts])[mine]
            assert figures[f"{what}_in_view"] == np.mean(pixels >= IN_VIEW_PIXELS), (who, what)
            assert figures[f"{what}_pixels_mean"] == pytest.approx(pixels.mean()), (who, what)
    assert 0 < report["online"]["learner"]["object_in_view"] < 0.5  # hidden, then seen
    assert report["online"]["expert"]["object_in_view"] > 0.9
    assert report["demonstrations"] == report["online"]
    table = capsys.readouterr().out
    assert "| object in view |" in table and "| online | learner | " in table
