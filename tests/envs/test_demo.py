"""The README's main job: the demo script runs the expert headless and writes an mp4."""

from __future__ import annotations

import imageio.v2 as imageio

from tests.envs.helpers import load_example


def test_demo_writes_a_video_and_reports_success(tmp_path, capsys):
    demo = load_example("demo")
    out = tmp_path / "demo.mp4"
    successes = demo.main(demo.parse_args(["--out", str(out), "--seed", "3"]))
    assert successes == [True]
    assert "success rate 1.00" in capsys.readouterr().out
    frames = [frame for frame in imageio.get_reader(out)]
    assert 40 < len(frames) < 250  # every second step of a 100-500 step episode
    # The 480 x 360 overview and the 120 x 90 viewpoint scaled 4x.
    assert frames[0].shape[:2] == (360, 480 + 4 * 120)
