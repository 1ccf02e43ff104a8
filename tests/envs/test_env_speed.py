"""benchmarks/env_speed.py --compare-with: two checkouts timed round by round."""

from __future__ import annotations

import importlib.util
import math
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_compare_times_both_checkouts_and_reports_ratios(capsys):
    spec = importlib.util.spec_from_file_location("env_speed", REPO / "benchmarks/env_speed.py")
    assert spec is not None and spec.loader is not None
    env_speed = importlib.util.module_from_spec(spec)
    sys.modules["env_speed"] = env_speed  # dataclasses look their module up there
    spec.loader.exec_module(env_speed)
    args = env_speed.Args(rounds=2, steps=5, backends=("mink",), compare_with=str(REPO))
    cores = os.sched_getaffinity(0)
    try:
        results = env_speed.compare(args)  # pins this process to one core ...
    finally:
        os.sched_setaffinity(0, cores)  # ... which the rest of the test session must not keep
    out = capsys.readouterr().out
    assert out.count(str(REPO / "drift_envs" / "__init__.py")) == 2  # both workers, this tree
    assert set(results) == {f"{config} mink" for config in env_speed.CONFIGS}
    for row in results.values():
        assert row["this_ms"] > 0 and row["other_ms"] > 0
        assert math.isfinite(row["ratio"]) and 0.2 < row["ratio"] < 5  # the same code
