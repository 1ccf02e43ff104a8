"""Metrics, summary and tables on synthetic run folders with known answers: task duration
(MSD) over all episodes and over successes, grouping by the full variant, the spread
convention (``drift_experiments.report``, and ``examples/plot_results.py`` that writes it)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from drift_experiments import report
from drift_policy.dagger import MetricsLog, read_metrics, summarize, task_durations
from tests.envs.helpers import EXAMPLES


def _records(
    algo: str, successes: list[bool], durations: list[int], ct: float, labels: int
) -> list[dict]:
    """Two offline epochs and one online iteration, the last with an evaluation."""
    common = {"algo": algo, "rank": 8, "trainable": 100, "labels_offline": 1000}
    common |= {"windows": 10, "interventions_total": 0}
    common |= {"online_successes": 0, "online_failures": 0, "loss": 0.5}
    offline = [
        {**common, "stage": "offline", "epoch": e, "batches": 10, "batch_time_sum_s": 1.0,
         "train_time_s": 1.0, "ct_s": float(e), "labels_online": 0}
        for e in (1, 2)
    ]  # fmt: skip
    online = {
        **common, "stage": "online", "iteration": 1, "batches": 5, "batch_time_sum_s": 1.0,
        "train_time_s": ct - 2.0, "ct_s": ct, "labels_online": labels,
        "eval_success_rate": sum(successes) / len(successes), "eval_split": "test",
        "eval_seeds": [200_000 + k for k in range(len(successes))],
        "eval_successes": successes, "eval_durations": durations,
    }  # fmt: skip
    return [*offline, online]


def _run_folder(root: Path, name: str, variant: str | None, records: list[dict]) -> Path:
    folder = root / name
    log = MetricsLog(folder / "metrics.jsonl")
    for record in records:
        log.append(record)
    if variant is not None:
        (folder / "settings.json").write_text(json.dumps({"variant": variant}))
    return folder


def test_summary_reports_task_duration_over_all_episodes_and_over_successes(tmp_path):
    records = _records("drift-dagger", [True, False, True, True], [100, 500, 200, 300], 9.0, 40)
    folder = _run_folder(tmp_path, "run", None, records)
    summary = summarize(list(read_metrics(folder / "metrics.jsonl")))
    # All four episodes (the failure at the 500-step cap): mean 275, sample std
    # sqrt((175^2 + 225^2 + 75^2 + 25^2) / 3); the three successes: 200 +- 100.
    assert summary["final_duration_all_mean"] == 275.0
    assert summary["final_duration_all_std"] == pytest.approx(math.sqrt(87_500 / 3))
    assert summary["final_duration_success_mean"] == 200.0
    assert summary["final_duration_success_std"] == 100.0
    assert summary["final_success_rate"] == 0.75 and summary["final_eval_episodes"] == 4
    assert summary["eval_split"] == "test" and summary["eval_seeds"] == [
        200_000 + k for k in range(4)
    ]
    assert summary["mbt_offline_s"] == pytest.approx(0.1) and summary["mbt_online_s"] == 0.2
    none = task_durations([500, 500], [False, False])
    assert none.success.mean is None and none.all.mean == 500 and none.all.std == 0.0


def test_table_groups_by_full_variant_with_sample_std(tmp_path):
    runs = [
        # Two decays of the same algorithm: never averaged into one row.
        ("a0", "drift-dagger", [True, True], [100, 200], 10.0, 400),
        ("a1", "drift-dagger", [True, False], [300, 500], 14.0, 600),
        ("b0", "drift-dagger-decay=linear", [False, False], [500, 500], 20.0, 800),
        ("b1", "drift-dagger-decay=linear", [True, True], [200, 200], 30.0, 1000),
        ("h0", "hg-dagger", [True, True], [150, 250], 8.0, 500),
    ]
    folders = [
        _run_folder(tmp_path, name, variant, _records(variant.split("-decay")[0], s, d, ct, n))
        for name, variant, s, d, ct, n in runs
    ]
    old = _run_folder(tmp_path, "old", None, _records("bc", [True, True], [100, 100], 12.0, 900))
    groups = report.group_runs([*folders, old, tmp_path / "not-a-run"])
    assert {k: len(v) for k, v in groups.items()} == {
        "bc": 1, "drift-dagger": 2, "drift-dagger-decay=linear": 2, "hg-dagger": 1,
    }  # fmt: skip
    table = report.comparison_table(groups)
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ") for line in table.splitlines()[2:6]}
    header = table.splitlines()[0].strip("| ").split(" | ")
    col = {name: header.index(name) for name in header}
    a, b = rows["drift-dagger"], rows["drift-dagger-decay=linear"]
    # Success 1.0 and 0.5: mean 0.75, sample std 0.354 (population std would say 0.25).
    assert a[col["final success"]] == "0.75 +- 0.35"
    assert b[col["final success"]] == "0.50 +- 0.71"
    # Durations: per-run means 150 and 400 (all), 150 and 300 (successes only).
    assert a[col["duration, all (steps)"]] == "275.0 +- 176.8"
    assert a[col["duration, successes (steps)"]] == "225.0 +- 106.1"
    assert b[col["duration, successes (steps)"]] == "200.0"  # one run with successes
    assert a[col["CT (s)"]] == "12 +- 3" and a[col["CT / hg-dagger"]] == "1.500"
    assert b[col["labels / bc"]] == f"{(1800 + 2000) / 2 / 1900:.3f}"
    assert rows["hg-dagger"][col["final success"]] == "1.00"  # one run: no spread
    assert "sample standard deviation over the runs (seeds)" in table
    # The script, as a user runs it.
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / "plot_results.py"), *map(str, folders),
         "--out", str(tmp_path / "p")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert {p.name for p in (tmp_path / "p").iterdir()} == {
        "success_vs_labels.png", "batch_time.png", "loss.png", "rank.png", "comparison.md",
    }  # fmt: skip
    assert done.stdout.count("| drift-dagger-decay=linear |") == 1


def test_runs_of_two_tasks_or_presets_are_never_one_row(tmp_path):
    def folder(group: str, variant: str, ct: float) -> Path:
        task, obs, preset = group.split("-")
        path = _run_folder(tmp_path / group, f"{variant}-s0", variant, _records(
            variant, [True, True], [100, 100], ct, 500))  # fmt: skip
        settings = {"variant": variant, "experiment": {"task": task, "obs": obs, "preset": preset}}
        (path / "settings.json").write_text(json.dumps(settings))
        return path

    folders = [
        folder("pick_place-state-cpu", "drift-dagger", 10.0),
        folder("microwave-state-cpu", "drift-dagger", 30.0),
        folder("pick_place-state-smoke", "drift-dagger", 50.0),
        folder("pick_place-state-cpu", "hg-dagger", 5.0),
        folder("microwave-state-cpu", "hg-dagger", 20.0),
    ]
    groups = report.group_runs(folders)
    assert {k: len(v) for k, v in groups.items()} == {
        "pick_place-state-cpu/drift-dagger": 1, "microwave-state-cpu/drift-dagger": 1,
        "pick_place-state-smoke/drift-dagger": 1, "pick_place-state-cpu/hg-dagger": 1,
        "microwave-state-cpu/hg-dagger": 1,
    }  # fmt: skip
    table = report.comparison_table(groups)
    header = table.splitlines()[0].strip("| ").split(" | ")
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ") for line in table.splitlines()[2:7]}
    ratio = header.index("CT / hg-dagger")
    # Each ratio is to hg-dagger of the same task and preset; none for the smoke preset.
    assert rows["pick_place-state-cpu/drift-dagger"][ratio] == "2.000"
    assert rows["microwave-state-cpu/drift-dagger"][ratio] == "1.500"
    assert rows["pick_place-state-smoke/drift-dagger"][ratio] == "-"
    # One group: rows are named by the variant alone.
    assert set(report.group_runs(folders[:1] + folders[3:4])) == {"drift-dagger", "hg-dagger"}
