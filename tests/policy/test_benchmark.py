"""benchmarks/rank_step.py runs end to end and its accounting is exact (tiny preset)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location("rank_step", ROOT / "benchmarks" / "rank_step.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["rank_step"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_rank_step_tiny_preset_accounting(tmp_path):
    bench = _load()
    out = tmp_path / "table.md"
    res = bench.main(bench.Args(preset="tiny", rounds=1, warmup=0, markdown=str(out)))
    memory, timing, predicted = res["memory"], res["timing"], res["predicted"]
    assert res["r_max"] == 128
    assert set(timing) == {"plain", "plain (a second copy)", "floor (issue)", "floor (ours)"} | {
        f"{label} = {128 // d}"
        for label, d in (
            ("r_max", 1),
            ("r_max/2", 2),
            ("r_max/4", 4),
            ("r_max/8", 8),
            ("r_max/32", 32),
        )
    }
    plain = memory["plain"]
    for name, mem in memory.items():
        # Adam keeps two moments per trainable number; the gradients are one more.
        assert mem["optimizer_state_numbers"] == 2 * mem["trainable"], name
        assert mem["gradient_numbers"] == mem["trainable"], name
        assert mem["grad_state_bytes"] == 4 * 3 * mem["trainable"], name
        assert timing[name]["ratio"] > 0
    assert memory["r_max = 128"]["trainable"] == plain["trainable"]
    assert memory["floor (issue)"]["trainable"] == memory["floor (ours)"]["trainable"]
    assert (
        memory["r_max/8 = 16"]["trainable"]
        < memory["r_max/2 = 64"]["trainable"]
        < plain["trainable"]
    )
    assert predicted["r_max = 128"] == pytest.approx(1.0)
    assert predicted["floor (ours)"] < 1.0
    assert "| r_max/8 = 16 |" in out.read_text()
    assert set(res["inference"]) == {
        "plain",
        "modulated r_max = 128",
        "modulated r_max/8 = 16",
        "demodulated (from r_max/8)",
    }
