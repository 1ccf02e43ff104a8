"""examples/dagger.py end to end on the smoke preset: every algorithm, the metrics file, the
summary, and a run killed with SIGKILL and restarted."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from drift_envs.data import EpisodeDataset
from drift_policy.dagger import read_metrics
from tests.envs.helpers import EXAMPLES, load_example

ALGOS = ("bc", "hg-dagger", "drift-dagger", "drift-dagger-lora", "drift-dagger-lora-sched")
FULL_RANK = 64  # the smoke U-Net (16, 32, 64): its largest layer's rank


@pytest.fixture(scope="module")
def dagger():
    return load_example("dagger")


def smoke_args(dagger, tmp: Path, algo: str, **extra):
    return dagger.Args(
        algo=algo,
        preset="smoke",
        out=str(tmp),
        demos=str(tmp.parent / "demos.zarr"),
        threads=1,
        videos=0,
        plots=False,
        progress=False,
        **extra,
    )


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_smoke_preset_runs_every_algorithm(dagger, tmp_path, algo):
    summary = dagger.main(smoke_args(dagger, tmp_path / "runs", algo))
    run_dir = tmp_path / "runs" / "pick_place-state-smoke" / f"{algo}-s0"
    records = list(read_metrics(run_dir / "metrics.jsonl"))
    preset = dagger.PRESETS["smoke"].dagger
    offline = [r for r in records if r["stage"] == "offline"]
    online = [r for r in records if r["stage"] == "online"]
    assert [r["epoch"] for r in offline] == list(range(1, preset["offline_epochs"] + 1))
    assert [r["iteration"] for r in online] == list(range(1, preset["online_iterations"] + 1))

    # Label accounting: demonstrations counted apart; online labels are the rollouts'.
    demos = EpisodeDataset.open(tmp_path / "demos.zarr")
    assert all(r["labels_offline"] == int(demos.expert_label_counts.sum()) for r in records)
    store = EpisodeDataset.open(run_dir / "online.zarr")
    assert len(store) == len(online)
    per_rollout = [r["rollout_labels"] for r in online]
    assert per_rollout == [int(n) for n in store.expert_label_counts]
    assert [r["labels_online"] for r in online] == list(np.cumsum(per_rollout))
    if algo == "bc":  # the expert drove every step
        assert all(r["rollout_labels"] == r["rollout_steps"] for r in online)
        assert all(r["rollout_interventions"] == 0 for r in online)
    else:
        assert all(r["rollout_interventions"] >= 1 for r in online)

    # Training time: cumulative, positive, only grows; batch times add up to it.
    ct = [r["ct_s"] for r in records]
    assert ct[0] > 0 and all(b >= a for a, b in itertools.pairwise(ct))
    assert sum(r["batch_time_sum_s"] for r in records) <= ct[-1] + 1e-9
    assert all(r["mbt_s"] > 0 and np.isfinite(r["loss"]) for r in records)

    # Ranks: the method and LoRA train r_min online; full-rank methods their full rank.
    r_min = preset["r_min"]
    if algo in ("bc", "hg-dagger"):
        assert all(r["rank"] == FULL_RANK for r in records)
        assert len({r["trainable"] for r in records}) == 1
    else:
        assert all(r["rank"] == r_min for r in online)
        assert online[-1]["trainable"] < records[0]["trainable"] or algo == "drift-dagger-lora"

    # Evaluations: after bootstrapping and every iteration (eval_every = 1), fixed seeds.
    evals = [r for r in records if "eval_success_rate" in r]
    assert len(evals) == 1 + preset["online_iterations"]
    for r in evals:
        assert len(r["eval_successes"]) == preset["eval_episodes"]
        assert r["eval_success_rate"] == np.mean(r["eval_successes"])
        assert r["eval_duration_mean"] == pytest.approx(np.mean(r["eval_durations"]))

    # The summary agrees with the metrics.
    assert summary["algo"] == algo
    assert summary["labels_online"] == online[-1]["labels_online"]
    assert summary["ct_s"] == pytest.approx(ct[-1])
    assert summary["final_success_rate"] == evals[-1]["eval_success_rate"]
    batches = sum(r["batches"] for r in records)
    assert summary["mbt_all_s"] == pytest.approx(
        sum(r["batch_time_sum_s"] for r in records) / batches
    )
    on_disk = json.loads((run_dir / "summary.json").read_text())
    assert on_disk["labels_total"] == summary["labels_total"]


@pytest.mark.slow
def test_outputs_videos_and_plots(dagger, tmp_path):
    args = smoke_args(dagger, tmp_path / "runs", "drift-dagger")
    args.videos, args.plots = 1, True
    summary = dagger.main(args)
    run_dir = tmp_path / "runs" / "pick_place-state-smoke" / "drift-dagger-s0"
    video = Path(summary["videos"][0]["path"])
    assert video.parent == run_dir / "videos" and video.stat().st_size > 1000
    for name in ("success_vs_labels", "batch_time", "loss", "rank"):
        png = run_dir / "plots" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _command(tmp: Path, run_dir: Path, algo: str) -> list[str]:
    return [
        sys.executable,
        str(EXAMPLES / "dagger.py"),
        f"--algo={algo}",
        "--preset=smoke",
        f"--out={tmp}",
        f"--run-dir={run_dir}",
        f"--demos={tmp / 'demos.zarr'}",
        "--threads=1",
        "--videos=0",
        "--no-plots",
        "--no-progress",
        "--online-iterations=5",
    ]


def _episodes(path: Path) -> list[dict]:
    store = EpisodeDataset.open(path)
    out = []
    for i in range(len(store)):
        out.append(
            {
                "actions": store.read(i, "actions"),
                "labels": store.read(i, "is_expert_label"),
                "agent_pos": store.read(i, "observations/agent_pos"),
            }
        )
    return out


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["drift-dagger", "drift-dagger-lora-sched"])
def test_killed_run_resumes_to_the_same_dataset(tmp_path, algo):
    env = {**os.environ, "PYTHONPATH": str(EXAMPLES.parent)}
    whole = tmp_path / "whole"
    subprocess.run(_command(tmp_path, whole, algo), check=True, env=env, capture_output=True)

    killed = tmp_path / "killed"
    kills = 0
    for wait_lines in (3, 5):  # killed during the online phase, twice
        proc = subprocess.Popen(
            _command(tmp_path, killed, algo),
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        metrics = killed / "metrics.jsonl"
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if metrics.exists() and len(metrics.read_text().splitlines()) >= wait_lines:
                break
            time.sleep(0.05)
        time.sleep(0.3)  # somewhere inside the next iteration
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            kills += 1
        proc.wait()
    assert kills >= 1
    done = subprocess.run(_command(tmp_path, killed, algo), env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]

    a, b = _episodes(whole / "online.zarr"), _episodes(killed / "online.zarr")
    assert len(a) == len(b) == 5
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x["labels"], y["labels"])
        np.testing.assert_array_equal(x["actions"], y["actions"])
        np.testing.assert_array_equal(x["agent_pos"], y["agent_pos"])
    ra = list(read_metrics(whole / "metrics.jsonl"))
    rb = list(read_metrics(killed / "metrics.jsonl"))
    assert [(r["stage"], r.get("epoch"), r.get("iteration")) for r in rb] == [
        (r["stage"], r.get("epoch"), r.get("iteration")) for r in ra
    ]
    for key in ("loss", "labels_online", "rank", "eval_success_rate", "eval_durations"):
        assert [r.get(key) for r in rb] == [r.get(key) for r in ra], key
    # The resumed run trained exactly as the uninterrupted one: same weights at the end.
    wa = torch.load(whole / "checkpoint.pt", weights_only=False)
    wb = torch.load(killed / "checkpoint.pt", weights_only=False)
    assert wa["policy"].keys() == wb["policy"].keys()
    for name, tensor in wa["policy"].items():
        torch.testing.assert_close(wb["policy"][name], tensor, rtol=0, atol=0, msg=name)
