"""The README's main job: the demo script runs the expert headless and writes an mp4."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "demo.py"


def test_demo_writes_a_video_and_reports_success(tmp_path):
    out = tmp_path / "demo.mp4"
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(out), "--seed", "3"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert "episode 0 (seed 3): success=True" in done.stdout
    assert "success rate 1.00" in done.stdout
    frames = [frame for frame in imageio.get_reader(out)]
    assert 40 < len(frames) < 250  # every second step of a 100-500 step episode
    # The 480 x 360 overview and the 120 x 90 viewpoint scaled 4x.
    assert frames[0].shape[:2] == (360, 480 + 4 * 120)


def test_demo_films_the_task_it_is_given(tmp_path):
    out = tmp_path / "occluded.mp4"
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--task", "occluded", "--out", str(out), "--seed", "1"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert "DriftMVS-Occluded-v0" in done.stdout
    assert "episode 0 (seed 1): success=True" in done.stdout
    assert sum(1 for _ in imageio.get_reader(out)) > 40


def test_demo_choices_match_the_registered_tasks():
    import importlib.util
    import typing

    import drift_envs

    module_spec = importlib.util.spec_from_file_location("demo_script", SCRIPT)
    module = importlib.util.module_from_spec(module_spec)
    sys.modules["demo_script"] = module  # dataclasses and typing look the module up
    try:
        module_spec.loader.exec_module(module)
        choices = typing.get_args(typing.get_type_hints(module.Args)["task"])
    finally:
        del sys.modules["demo_script"]
    assert set(choices) == set(drift_envs.TASKS)
