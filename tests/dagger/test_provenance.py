"""What the application records about each part of a run (``DaggerRunner(provenance=...)``):
merged into that part's entry of the summary's ``sessions`` by a real smoke run of the loop,
each resumed part with its own; bad provenance refused before anything runs; and the loop
itself imports neither drift_envs nor MuJoCo to do it."""

from __future__ import annotations

import json
import math
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from drift_experiments import build
from drift_policy.dagger import DaggerConfig, DaggerRunner, World, read_metrics
from tests.experiments.test_runs import smoke

LOOP_FIELDS = {"torch_threads", "cpus", "loadavg_at_start", "world_size", "backend"}


def _run(out: Path, run_dir: Path, provenance: dict[str, Any]) -> dict[str, Any]:
    """The smoke run of drift-dagger with one online iteration, built as the experiments
    build it, with ``provenance``."""
    runner = build.make_runner(smoke(out, run_dir, online_iterations=1), World.single(), provenance)
    try:
        return runner.run()
    finally:
        runner.online.close()  # type: ignore[attr-defined]
        runner.env.close()


@pytest.mark.slow
def test_each_part_of_a_run_records_its_provenance(tmp_path):
    out, run_dir = tmp_path / "out", tmp_path / "run"
    first = {
        "git_commit": "0123abc",
        "git_dirty": True,
        "versions": {"torch": torch.__version__, "drift-mvs": "0.3.0"},
        "cpu_model": platform.processor() or "unknown",
    }
    summary = _run(out, run_dir, first)
    records = list(read_metrics(run_dir / "metrics.jsonl"))
    assert [r["stage"] for r in records] == ["offline", "offline", "online"]
    (session,) = summary["sessions"]
    assert session == {**{k: session[k] for k in LOOP_FIELDS}, **first}
    assert session["world_size"] == 1 and session["torch_threads"] == torch.get_num_threads()

    # Started again, the finished run trains nothing and records its new part beside the
    # first, each with its own provenance.
    second = {"git_commit": "4567def", "git_dirty": False}
    again = _run(out, run_dir, second)
    assert list(read_metrics(run_dir / "metrics.jsonl")) == records
    assert [s.get("git_commit") for s in again["sessions"]] == ["0123abc", "4567def"]
    assert again["sessions"][0] == session
    assert set(again["sessions"][1]) == LOOP_FIELDS | set(second)
    assert json.loads((run_dir / "summary.json").read_text()) == again


@pytest.mark.parametrize(
    ("provenance", "error", "message"),
    [
        ({"world_size": 4}, ValueError, r"keys \['world_size'\] are the loop's own"),
        ({1: "a"}, ValueError, r"keys must be strings, got \[1\]"),
        ({"cpu": object()}, ValueError, r"must hold JSON values .*object"),
        ({"load": math.nan}, ValueError, r"must hold JSON values"),
        (["git", "abc"], TypeError, r"provenance must be a mapping, got list"),
    ],
)
def test_bad_provenance_is_refused_before_anything_runs(tmp_path, provenance, error, message):
    run_dir = tmp_path / "run"
    with pytest.raises(error, match=message):
        DaggerRunner(
            DaggerConfig(), None, None, None, None, None, {}, run_dir,  # type: ignore[arg-type]
            provenance=provenance,
        )  # fmt: skip
    assert not run_dir.exists()


def test_provenance_is_copied_when_the_runner_is_built(tmp_path):
    """The application's dict may change afterwards; the runner keeps what it was given."""
    from drift_policy.dagger.loop import _check_provenance

    given = {"versions": {"torch": "2.0"}, "tags": ("a", "b")}
    kept = _check_provenance(given)
    given["versions"]["torch"] = "9.9"
    assert kept == {"versions": {"torch": "2.0"}, "tags": ["a", "b"]}
    assert _check_provenance(None) == {}


def test_the_loop_imports_neither_drift_envs_nor_mujoco():
    code = (
        "import sys\nimport drift_policy.dagger, drift_policy.dagger.loop\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('drift_envs', 'mujoco')))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"
