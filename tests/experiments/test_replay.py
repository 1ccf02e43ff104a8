"""Replaying a run's online episodes to another learner (drift_experiments.replay): the replay
trains exactly as the loop trains after a rollout, so replaying a run to its own learner gives
back the run's online losses bit for bit; another learner is scored on the same episodes."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from drift_experiments import PRESETS, Output, Settings, run
from drift_experiments.replay import replay
from drift_policy.dagger import read_metrics

pytestmark = pytest.mark.slow


def smoke(out: Path, run_dir: Path | None, algo: str) -> Settings:
    return Settings(
        algo=algo,
        preset="smoke",
        eval_split="validation",
        config=dataclasses.replace(PRESETS["smoke"], online_iterations=3),
        output=Output(out=str(out), run_dir=None if run_dir is None else str(run_dir),
                      videos=0, plots=False, progress=False, threads=1),
    )  # fmt: skip


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> tuple[Path, Path]:
    """A finished hg-dagger smoke run with three online episodes, and its OUT folder."""
    out = tmp_path_factory.mktemp("replay")
    run(smoke(out, out / "hg-source", "hg-dagger"))
    return out, out / "hg-source"


def test_replaying_a_run_to_its_own_learner_gives_back_its_online_losses(source):
    out, run_dir = source
    summary = replay(smoke(out, None, "hg-dagger"), run_dir, out / "hg-replay")
    online = [r for r in read_metrics(run_dir / "metrics.jsonl") if r["stage"] == "online"]
    text = (out / "hg-replay" / "replay.jsonl").read_text()
    lines = [json.loads(t) for t in text.splitlines()]
    assert [x["loss"] for x in lines] == [r["loss"] for r in online]
    assert summary["iterations"] == len(online) == 3
    assert all(math.isfinite(x["prequential_loss"]) for x in lines if x["episode_windows"])


def test_another_learner_is_scored_on_the_same_episodes(source):
    out, run_dir = source
    summary = replay(smoke(out, None, "drift-dagger"), run_dir, out / "drift-replay", iterations=2)
    text = (out / "drift-replay" / "replay.jsonl").read_text()
    lines = [json.loads(t) for t in text.splitlines()]
    assert [x["iteration"] for x in lines] == [1, 2]
    assert all(x["rank"] < 64 for x in lines)  # trained factored, below the smoke U-Net's 64
    assert summary["settings"]["algo"] == "drift-dagger"
    assert (out / "drift-replay" / "final.pt").exists()
    saved = json.loads((out / "drift-replay" / "summary.json").read_text())
    assert saved["iterations"] == 2 and saved["source"] == str(run_dir)


def test_a_source_without_online_episodes_is_refused(source, tmp_path):
    out, _ = source
    empty = tmp_path / "empty"
    no_online = dataclasses.replace(PRESETS["smoke"], online_iterations=0)
    run(dataclasses.replace(smoke(out, empty, "hg-dagger"), config=no_online))
    with pytest.raises(ValueError, match="holds no online episode"):
        replay(smoke(out, None, "drift-dagger"), empty, tmp_path / "r")
