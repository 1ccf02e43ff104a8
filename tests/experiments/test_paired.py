"""Paired comparisons of two variants: pairs by (training seed, evaluation seed), the exact
McNemar p-value, and the script over real committed results."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from drift_experiments.report import PairedOutcomes, paired_outcomes
from drift_policy.dagger import MetricsLog

REPOSITORY = Path(__file__).resolve().parents[2]


def _run(folder: Path, successes: list[bool], seeds: list[int] | None = None) -> None:
    log = MetricsLog(folder / "metrics.jsonl")
    seeds = seeds or [200_000 + k for k in range(len(successes))]
    log.append({"stage": "offline", "eval_seeds": seeds, "eval_successes": [True] * len(seeds)})
    log.append({"stage": "online", "eval_seeds": seeds, "eval_successes": successes})


def test_pairs_are_counted_by_training_and_evaluation_seed(tmp_path):
    T, F = True, False
    _run(tmp_path / "hg-dagger-s0", [T, T, F])
    _run(tmp_path / "drift-dagger-s0", [T, F, T])
    _run(tmp_path / "hg-dagger-s1", [T, T, T])
    _run(tmp_path / "drift-dagger-s1", [F, F, T])
    _run(tmp_path / "hg-dagger-s2", [T, T, T])  # no partner: left out
    found = paired_outcomes(tmp_path, "hg-dagger", "drift-dagger")
    assert found == PairedOutcomes(pairs=6, a_successes=5, b_successes=3, only_a=3, only_b=1)
    # 3 against 1 of 4 discordant pairs: P(at most 1 of 4 fair coins, either side) = 10/16.
    assert found.p_value == pytest.approx(10 / 16)
    _run(tmp_path / "drift-dagger-s2", [T, T], seeds=[100_000, 100_001])
    with pytest.raises(ValueError, match="different seeds"):
        paired_outcomes(tmp_path, "hg-dagger", "drift-dagger")


def test_a_variant_is_not_paired_with_runs_of_a_longer_name(tmp_path):
    T, F = True, False
    _run(tmp_path / "hg-dagger-s0", [T, T, T])
    _run(tmp_path / "drift-dagger-lora-s0", [T, T, F])
    _run(tmp_path / "drift-dagger-lora-sched-s0", [F, F, F])  # also matches "lora-s*"
    _run(tmp_path / "hg-dagger-s1", [T, T, T])
    _run(tmp_path / "drift-dagger-lora-sched-s1", [F, F, F])  # no drift-dagger-lora-s1
    found = paired_outcomes(tmp_path, "hg-dagger", "drift-dagger-lora")
    assert found == PairedOutcomes(pairs=3, a_successes=3, b_successes=2, only_a=1, only_b=0)


def test_a_group_joined_from_a_rerun_and_the_runs_it_did_not_repeat(tmp_path):
    T, F = True, False
    new, old = tmp_path / "new", tmp_path / "old"
    _run(old / "hg-dagger-s0", [F, F, F])  # replaced by the rerun's s0
    _run(old / "hg-dagger-s1", [T, T, F])
    _run(old / "drift-dagger-s1", [F, F, F])  # replaced by the rerun's s1
    _run(new / "hg-dagger-s0", [T, T, T])
    _run(new / "drift-dagger-s0", [T, F, T])
    _run(new / "drift-dagger-s1", [T, T, T])
    found = paired_outcomes(f"{new}+{old}", "hg-dagger", "drift-dagger")
    # s0: new HG TTT against new D TFT; s1: old HG TTF against new D TTT
    assert found == PairedOutcomes(pairs=6, a_successes=5, b_successes=5, only_a=1, only_b=1)
    assert paired_outcomes(new, "hg-dagger", "drift-dagger").pairs == 3  # s0 only
    # each variant its own folders: HG from both, drift-dagger from the rerun only
    _run(old / "drift-dagger-s2", [F, F, F])  # an older drift-dagger: must not be paired
    _run(old / "hg-dagger-s2", [T, T, T])
    joined = f"{new}+{old}"
    assert paired_outcomes(joined, "hg-dagger", "drift-dagger").pairs == 9  # s2 from old
    found = paired_outcomes(f"{joined}:{new}", "hg-dagger", "drift-dagger")
    assert found == PairedOutcomes(pairs=6, a_successes=5, b_successes=5, only_a=1, only_b=1)
    with pytest.raises(FileNotFoundError, match="missing"):
        paired_outcomes(f"{new}+{tmp_path / 'missing'}", "hg-dagger", "drift-dagger")


def test_the_exact_mcnemar_test():
    assert PairedOutcomes(10, 5, 5, 0, 0).p_value == 1.0  # no discordant pair
    assert PairedOutcomes(25, 20, 5, 20, 5).p_value == pytest.approx(
        2 * sum(math.comb(25, i) for i in range(6)) / 2**25
    )
    assert PairedOutcomes(6, 6, 0, 6, 0).p_value == pytest.approx(2 / 64)
    assert PairedOutcomes(2, 1, 1, 1, 1).p_value == 1.0  # capped at 1


def test_the_script_on_the_committed_results():
    groups = [
        "results/2026-12-20-epyc/pick_place-state-cpu",
        "results/2026-12-15-to-20/microwave-state-cpu",
    ]
    done = subprocess.run(
        [sys.executable, "examples/paired_test.py", *groups],
        capture_output=True, text=True, cwd=REPOSITORY,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "| pooled | 180 | 179 | 170 | 10 | 1 | 0.012 |" in done.stdout
