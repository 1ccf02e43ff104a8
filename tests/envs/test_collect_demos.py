"""Expert demonstrations into a dataset (examples/collect_demos.py, run as a user runs it, and
drift_envs.data.collect_expert_episodes under it): failed ones handled as told, a progress bar
whose postfix is up to date."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np

from drift_envs.data import EpisodeDataset, collect_expert_episodes

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "collect_demos.py"


def collect_demos(*argv: str) -> str:
    """The script's standard output; a failure shows its standard error."""
    done = subprocess.run([sys.executable, str(SCRIPT), *argv], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_collects_successful_demonstrations_with_a_video(tmp_path):
    out = tmp_path / "demos.zarr"
    argv = ["--task", "pick_place", "--episodes", "3", "--out", str(out), "--video", "1"]
    printed = collect_demos(*argv, "--width", "32", "--height", "32", "--no-progress")
    assert "success rate 1.00 (3/3 attempts)" in printed
    dataset = EpisodeDataset.open(out)
    assert dataset.metadata["collection"]["success_rate"] == 1.0
    assert len(dataset) == 3 and dataset.successes.all()
    assert dataset.env_id == "DriftMVS-PickPlace-v0"
    assert dataset.env_kwargs == {"obs_type": "pixels_agent_pos", "width": 32, "height": 32}
    assert dataset.metadata["failed_episodes"] == "discarded"
    assert dataset.metadata["collection"]["attempts"] == 3
    np.testing.assert_array_equal(dataset.expert_label_counts, dataset.lengths)
    assert [e.attrs["seed"] for e in dataset] == [0, 1, 2]
    assert dataset[0].observation("pixels/viewpoint").shape == (dataset.lengths[0], 32, 32, 3)
    assert dataset[0].observation("environment_state").shape == (dataset.lengths[0], 16)
    videos = sorted(tmp_path.glob("*.mp4"))
    assert [v.name for v in videos] == ["demos_000.mp4"]
    frames = [frame for frame in imageio.get_reader(videos[0])]
    assert len(frames) == (dataset.lengths[0] + 1) // 2 + 1  # every second step, and the end
    assert frames[0].shape == (360, 480 + 11 * 32, 3)  # 480x360 overview, viewpoint 11x


def test_failed_episodes_are_kept_when_told_and_labels_are_the_experts(tmp_path):
    out = tmp_path / "noisy.zarr"
    collect_demos(
        "--task=microwave", "--episodes=1", f"--out={out}", "--obs-type=state",
        "--action-noise=0.3", "--keep-failed", "--no-progress",
    )  # fmt: skip
    dataset = EpisodeDataset.open(out)
    summary = dataset.metadata["collection"]
    assert summary == {**summary, "attempts": 1, "successes": 0, "stored": 1}
    assert dataset.metadata["failed_episodes"] == "kept"
    assert not dataset.successes[0] and dataset[0].attrs["truncated"]
    actions = dataset.read(0, "actions")
    assert len(actions) == 500
    # The stored labels are the expert's smooth commands, not the executed noisy actions
    # (whose steps would differ by 0.3 * sqrt(2) = 0.42 on average).
    steps = np.abs(np.diff(actions[:, :3], axis=0))
    print(f"label steps: median {np.median(steps):.4f}, max {steps.max():.4f}")
    assert np.median(steps) < 0.02


def test_the_progress_bar_shows_each_episode_with_its_own_attempt_count(tmp_path, capsys):
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state", max_episode_steps=125)
    dataset = EpisodeDataset.create(tmp_path / "d.zarr", env_id="DriftMVS-PickPlace-v0")
    # Cut at 125 steps the expert fails on some seeds (0 and 3 take 126 and 127 steps): the
    # attempts run ahead of the stored count.
    result = collect_expert_episodes(env, dataset, 3, keep_failed=False, max_attempts=12)
    env.close()
    assert result.stored == len(dataset) == 3 and result.attempts > 3
    frames = re.split(r"[\r\n]", capsys.readouterr().err)
    shown = [
        (int(m.group(1)), int(m.group(2)))
        for f in frames
        if (m := re.search(r" (\d+)/3 .*attempts=(\d+)", f))
    ]
    assert shown, frames
    # Each rendering shows the stored count with the attempts that produced it: never a
    # count from this episode beside the attempts of the one before.
    kept = {e.attrs["attempt"] for e in dataset}
    assert shown[-1] == (3, result.attempts)
    assert all(n == sum(k in kept for k in range(a)) for n, a in shown), shown
