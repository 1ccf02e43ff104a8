"""benchmarks/lerobot_step.py runs LeRobot's step for every variant and reports its ratios
(the figures themselves are the benchmark's, not a test's)."""

from __future__ import annotations

import re

import pytest

from tests.lerobot.lerobot_helpers import load_benchmark, require_lerobot

require_lerobot()

pytestmark = pytest.mark.lerobot


def test_the_benchmark_times_plain_and_both_rank_policies(tmp_path):
    bench = load_benchmark()
    report = bench.main(
        ["--down-dims", "16", "32", "64", "--horizon", "16", "--batch", "4", "--rounds", "1",
         "--divisors", "2", "--markdown", str(tmp_path / "report.md")]
    )  # fmt: skip
    assert "r_max 64" in report
    rows = {
        line.split("|")[1].strip(): line for line in report.splitlines() if line.startswith("| ")
    }
    assert any(name.startswith("uniform r_max/2 (") for name in rows)
    assert any(name.startswith("relative r_max/2 (") for name in rows)
    for name, line in rows.items():
        if name.startswith(("uniform", "relative", "plain (a second")):
            ratio = float(line.split("|")[3])
            assert 0.05 < ratio < 20, line
    assert (tmp_path / "report.md").read_text().strip() == report.strip()
    trainable = [int(m.replace(",", "")) for m in re.findall(r"\(([\d,]+) trainable\)", report)]
    assert trainable[0] > max(trainable[1:])  # plain trains more than either modulated copy
