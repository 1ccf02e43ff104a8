"""The README's main job: the demo script runs the expert headless and writes an mp4."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import imageio.v2 as imageio

DEMO = Path(__file__).resolve().parents[2] / "examples" / "demo.py"


def _load_demo():
    spec = importlib.util.spec_from_file_location("demo", DEMO)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["demo"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_demo_writes_a_video_and_reports_success(tmp_path, capsys):
    demo = _load_demo()
    out = tmp_path / "demo.mp4"
    successes = demo.main(demo.parse_args(["--out", str(out), "--seed", "3"]))
    assert successes == [True]
    assert "success rate 1.00" in capsys.readouterr().out
    frames = [frame for frame in imageio.get_reader(out)]
    assert 40 < len(frames) < 250  # every second step of a 100-500 step episode
    assert frames[0].shape[0] == 360 and frames[0].shape[1] == 480 + 4 * 120
