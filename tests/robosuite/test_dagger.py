"""Lift and Can through the DAgger loop (drift_experiments.run at the smoke preset): every
algorithm, the demonstrations they collect, pixel observations, videos, the Expert row and the
paper's benchmark table for robosuite's tasks."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from tests.robosuite.robosuite_helpers import require_robosuite

require_robosuite()

import robosuite_drift  # noqa: E402

from drift_envs.data import EpisodeDataset  # noqa: E402
from drift_experiments import Output, Settings, preset_for, run  # noqa: E402
from drift_experiments.expert import ExpertSettings, evaluate_expert  # noqa: E402
from drift_experiments.sweep import SweepSettings, reproduce  # noqa: E402
from drift_policy.dagger import read_metrics  # noqa: E402

pytestmark = [pytest.mark.robosuite, pytest.mark.slow]

ALGOS = ("bc", "hg-dagger", "drift-dagger", "drift-dagger-lora", "drift-dagger-lora-sched")


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    """One OUT folder per module: each task's smoke demonstrations are collected once."""
    return tmp_path_factory.mktemp("runs")


def smoke(out: Path, run_dir: Path, task: str, algo: str, videos: int = 0, **changes) -> Settings:
    config = dataclasses.replace(preset_for("smoke", task), **changes)
    output = Output(out=str(out), run_dir=str(run_dir), videos=videos, plots=False,
                    progress=False, threads=1)  # fmt: skip
    return Settings(algo=algo, task=task, preset="smoke", config=config, output=output)


def demo_cache(out: Path, task: str, obs: str = "state") -> Path:
    size = "-16px" if obs != "state" else ""
    name = f"{task}-{obs}{size}-2-max48-robosuite{robosuite_drift.__version__}.zarr"
    return out / "demos" / name


@pytest.mark.parametrize("algo", ALGOS)
def test_every_algorithm_runs_on_lift(out, tmp_path, algo):
    run_dir = tmp_path / algo
    summary = run(smoke(out, run_dir, "lift", algo))
    records = list(read_metrics(run_dir / "metrics.jsonl"))
    assert [r["stage"] for r in records] == ["offline", "offline", "online", "online"]
    assert all(np.isfinite(r["loss"]) for r in records)
    online = [r for r in records if r["stage"] == "online"]
    if algo == "bc":
        assert all(r["rollout_labels"] == r["rollout_steps"] for r in online)
    else:
        assert all(r["rollout_interventions"] >= 1 for r in online)  # the gate handed over
    if algo != "bc" and algo != "hg-dagger":
        assert records[-1]["rank"] == 8  # the smoke preset's r_min
    assert summary["final_eval_episodes"] == 2 and summary["eval_seeds"] == [200_000, 200_001]

    # The demonstrations: the expert's rollouts, every step labelled, in the robosuite cache.
    demos = EpisodeDataset.open(demo_cache(out, "lift"))
    assert len(demos) == 2 and demos.env_id == robosuite_drift.TASKS["lift"]
    assert demos.read(0, "actions").shape == (48, 8)
    assert demos.read(0, "observations/environment_state").shape == (48, 10)
    assert demos.read(0, "is_expert_label").all()
    store = EpisodeDataset.open(run_dir / "online.zarr")
    assert len(store) == 2 and store.env_id == robosuite_drift.TASKS["lift"]
    assert summary["labels_online"] == int(store.expert_label_counts.sum())


def test_can_runs_with_pixels_and_films_its_evaluations(out, tmp_path):
    run_dir = tmp_path / "can"
    # One online iteration and one evaluation episode: images cost (25 ms a step on a CPU).
    settings = smoke(out, run_dir, "can", "drift-dagger", videos=1, obs="pixels_agent_pos",
                     online_iterations=1, eval_episodes=1, eval_batch=1)  # fmt: skip
    summary = run(settings)
    store = EpisodeDataset.open(run_dir / "online.zarr")
    frames = store.read(0, "observations/pixels/agentview")
    assert frames.shape == (store.lengths[0], 16, 16, 3) and frames.dtype == np.uint8
    assert frames.std() > 0
    assert (run_dir / "videos" / "eval_seed200000.mp4").stat().st_size > 1000
    assert summary["final_rank"] == 8
    experiment = json.loads((run_dir / "settings.json").read_text())["experiment"]
    assert experiment["task"] == "can" and experiment["obs"] == "pixels_agent_pos"


def test_the_expert_row_evaluates_the_scripted_expert(tmp_path):
    path = tmp_path / "expert.json"
    result = evaluate_expert(ExpertSettings(task="lift", episodes=2, out=str(path)))
    assert result["final_success_rate"] == 1.0
    assert result["eval_seeds"] == [200_000, 200_001]
    assert json.loads(path.read_text())["settings"]["task"] == "lift"


def test_the_benchmark_table_sets_the_papers_lift_numbers_beside_ours(tmp_path):
    markdown = reproduce(
        SweepSettings(table="benchmark", preset="smoke", task="lift", seeds=1,
                      report_only=True, out=str(tmp_path))
    )  # fmt: skip
    assert "### robosuite Lift" in markdown and "MVS" not in markdown.split("###")[1]
    rows = {line.split("|")[1].strip(): line for line in markdown.splitlines() if "|" in line}
    assert "| 0.88 |" in rows["HG"] and "| 0.54 |" in rows["D(LR)"]  # the paper's SR
    assert "missing" in rows["HG"]  # nothing ran: our column says so
    assert (tmp_path / "tables" / "benchmark-smoke-lift.md").is_file()
