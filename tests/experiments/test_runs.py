"""DAgger runs end to end on the smoke preset (drift_experiments.run): every algorithm, the
metrics file, the summary and its provenance, pixel observations, videos and plots, resuming
(a run killed with SIGKILL and restarted; output options that do not block a resume;
--fresh), and the command line itself."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import drift_envs
from drift_envs.data import EpisodeDataset
from drift_experiments import PRESETS, Output, Settings, run
from drift_policy.dagger import read_metrics
from tests.dagger.helpers import kill_during_online
from tests.optional import require_torchao

REPOSITORY = Path(__file__).resolve().parents[2]


def demo_cache(out: Path, name: str) -> Path:
    """Where the runs cache demonstrations (keyed on drift_envs' version)."""
    return out / "demos" / f"{name}-envs{drift_envs.__version__}.zarr"


ALGOS = ("bc", "hg-dagger", "drift-dagger", "drift-dagger-lora", "drift-dagger-lora-sched",
         "drift-dagger-qr", "drift-dagger-mplo", "drift-dagger-dsr", "qlora-dagger")  # fmt: skip
FULL_RANK = 64  # the smoke U-Net (16, 32, 64): its largest layer's rank
OUTPUT_FIELDS = {f.name for f in dataclasses.fields(Output)}


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    """One OUT folder per module: the smoke demonstrations are collected once."""
    return tmp_path_factory.mktemp("runs")


def smoke(out: Path, run_dir: Path, algo: str = "drift-dagger", **changes) -> Settings:
    """The smoke preset's settings with ``changes`` to its config or output fields."""
    output = {"videos": 0, "plots": False, "progress": False, "threads": 1}
    output |= {k: v for k, v in changes.items() if k in OUTPUT_FIELDS}
    config = {k: v for k, v in changes.items() if k not in OUTPUT_FIELDS}
    return Settings(
        algo=algo,
        preset="smoke",
        config=dataclasses.replace(PRESETS["smoke"], **config),
        output=Output(out=str(out), run_dir=str(run_dir), **output),
    )


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_smoke_preset_runs_every_algorithm(out, tmp_path, algo, capsys):
    if algo == "qlora-dagger":
        require_torchao()
    run_dir = tmp_path / algo
    summary = run(smoke(out, run_dir, algo))
    records = list(read_metrics(run_dir / "metrics.jsonl"))
    preset = PRESETS["smoke"]
    offline = [r for r in records if r["stage"] == "offline"]
    online = [r for r in records if r["stage"] == "online"]
    assert [r["epoch"] for r in offline] == list(range(1, preset.offline_epochs + 1))
    assert [r["iteration"] for r in online] == list(range(1, preset.online_iterations + 1))

    # Label accounting: demonstrations counted apart; online labels are the rollouts'.
    demos = EpisodeDataset.open(demo_cache(out, "pick_place-state-2-max48"))
    assert all(r["labels_offline"] == int(demos.expert_label_counts.sum()) for r in records)
    store = EpisodeDataset.open(run_dir / "online.zarr")
    assert len(store) == len(online)
    per_rollout = [r["rollout_labels"] for r in online]
    assert per_rollout == [int(n) for n in store.expert_label_counts]
    assert [r["labels_online"] for r in online] == list(np.cumsum(per_rollout))
    assert [r["rollout_seed"] for r in online] == [10_001, 10_002]  # seed 0's online band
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
    if algo in ("bc", "hg-dagger"):
        assert all(r["rank"] == FULL_RANK for r in records)
        assert len({r["trainable"] for r in records}) == 1
    else:
        assert all(r["rank"] == preset.r_min for r in online)
        assert online[-1]["trainable"] < records[0]["trainable"] or algo == "drift-dagger-lora"

    # Evaluations: after bootstrapping and every iteration (eval_every = 1), test seeds.
    evals = [r for r in records if "eval_success_rate" in r]
    assert len(evals) == 1 + preset.online_iterations
    for r in evals:
        assert r["eval_split"] == "test" and r["eval_seeds"] == [200_000, 200_001]
        assert len(r["eval_successes"]) == preset.eval_episodes
        assert r["eval_success_rate"] == np.mean(r["eval_successes"])
        assert r["eval_duration_all_mean"] == pytest.approx(np.mean(r["eval_durations"]))
        assert "eval_object_in_view" not in r  # state observations count no pixels
    assert not any(name.startswith("info/") for name in store.schema)

    # The summary agrees with the metrics, and is the file on disk.
    assert summary["algo"] == algo
    assert summary["labels_online"] == online[-1]["labels_online"]
    assert summary["ct_s"] == pytest.approx(ct[-1])
    assert summary["final_success_rate"] == evals[-1]["eval_success_rate"]
    assert summary["eval_split"] == "test" and summary["eval_seeds"] == [200_000, 200_001]
    batches = sum(r["batches"] for r in records)
    assert summary["mbt_all_s"] == pytest.approx(
        sum(r["batch_time_sum_s"] for r in records) / batches
    )
    assert json.loads((run_dir / "summary.json").read_text()) == summary
    assert summary["sessions"][0]["torch_threads"] == 1
    # Provenance: the commit of this checkout (and whether it had changes), the versions of
    # what computed it and the processor, recorded with the part of the run that trained.
    session = summary["sessions"][0]
    head = subprocess.run(["git", "-C", str(REPOSITORY), "rev-parse", "HEAD"],
                          capture_output=True, text=True)  # fmt: skip
    if head.returncode == 0:
        assert session["commit"] == head.stdout.strip() and isinstance(session["dirty"], bool)
    assert session["versions"]["torch"] == torch.__version__
    assert session["versions"]["numpy"] == np.__version__ and session["versions"]["mujoco"]
    assert session["cpu"] and session["python"]

    # The figures are printed once, as one key/value table (no markdown table).
    printed = capsys.readouterr().out
    assert printed.count("cumulative training time (s)") == 1 and "|" not in printed
    assert "evaluating the learner alone: 2 episodes on the test seeds 200000-200001" in printed


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["hg-dagger", "drift-dagger"])
def test_pixel_observations_through_the_loop(out, tmp_path, algo):
    run_dir = tmp_path / "pixels"
    summary = run(smoke(out, run_dir, algo, obs="pixels_agent_pos"))
    store = EpisodeDataset.open(run_dir / "online.zarr")
    assert len(store) == 2 and store.env_kwargs["width"] == 16
    frames = store.read(0, "observations/pixels/viewpoint")
    assert frames.shape == (store.lengths[0], 16, 16, 3) and frames.dtype == np.uint8
    assert frames.std() > 0  # real images, not blanks
    demos = EpisodeDataset.open(demo_cache(out, "pick_place-pixels_agent_pos-16px-2-max48"))
    assert demos[0].observation("pixels/viewpoint").shape[1:] == (16, 16, 3)
    # What the camera showed is recorded with every step, online and in the demonstrations.
    for data in (store, demos):
        for i in range(2):
            pixels = data.read(i, "info/object_pixels")
            assert pixels.shape == (data.lengths[i],) and pixels.max() > 0
            assert data.read(i, "info/target_pixels").shape == (data.lengths[i],)
    records = list(read_metrics(run_dir / "metrics.jsonl"))
    assert all(np.isfinite(r["loss"]) for r in records) and len(records) == 4
    evals = [r for r in records if "eval_success_rate" in r]
    assert len(evals) == 3
    for r in evals:  # the learner's evaluation steps with the object in view
        assert 0.0 <= r["eval_object_in_view"] <= 1.0 and r["eval_object_pixels_mean"] > 0
    # The policy read the image: its checkpoint holds the image encoder's weights.
    weights = torch.load(run_dir / "checkpoint.pt", weights_only=False)["trainer"]["policy"]
    assert any(".viewpoint." in name or "image" in name for name in weights)
    assert summary["final_eval_episodes"] == 2
    if algo == "drift-dagger":
        assert records[-1]["rank"] == 8


@pytest.mark.slow
def test_outputs_videos_and_plots(out, tmp_path, capsys):
    run_dir = tmp_path / "run"
    run(smoke(out, run_dir, videos=1, plots=True))
    video = run_dir / "videos" / "eval_seed200000.mp4"
    assert video.stat().st_size > 1000
    for name in ("success_vs_labels", "batch_time", "loss", "rank"):
        png = run_dir / "plots" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert "writing 1 evaluation videos" in printed and "eval_seed200000.mp4" in printed


@pytest.mark.slow
def test_finished_runs_resume_with_other_display_options_and_fresh_starts_over(
    out, tmp_path, capsys
):
    run_dir = tmp_path / "run"
    first = run(smoke(out, run_dir, videos=1))
    metrics = (run_dir / "metrics.jsonl").read_text()
    files = {path.name: path.read_bytes() for path in run_dir.iterdir() if path.is_file()}
    video = run_dir / "videos" / "eval_seed200000.mp4"
    filmed_at_the_end = imageio.mimread(video)
    video.unlink()
    demos = demo_cache(out, "pick_place-state-2-max48")
    demos_stamp = (demos.stat().st_ino, demos.stat().st_mtime_ns)
    capsys.readouterr()

    # Display options and --threads are not settings: the finished run is recognised.
    again = run(smoke(out, run_dir, progress=True, plots=True, videos=1, threads=2))
    printed = capsys.readouterr().out
    assert "holds a complete run (2 offline epochs, 2 online iterations): nothing to train" in (
        printed
    )
    assert printed.count("cumulative training time (s)") == 1
    assert again == first and (run_dir / "metrics.jsonl").read_text() == metrics
    # Nothing was trained or rewritten; --videos filmed the finished policy from the
    # checkpoint: the same episode, frame for frame, as the video written at the end.
    assert files == {path.name: path.read_bytes() for path in run_dir.iterdir() if path.is_file()}
    filmed_again = imageio.mimread(video)
    assert len(filmed_again) == len(filmed_at_the_end) > 5
    for frame, original in zip(filmed_again, filmed_at_the_end, strict=True):
        np.testing.assert_array_equal(frame, original)

    # A setting is: another experiment in the same folder is refused, naming what changed.
    with pytest.raises(SystemExit, match=r"(?s)settings.takeover_steps.*\(16, 8\).*--fresh"):
        run(smoke(out, run_dir, takeover_steps=8))

    # --fresh deletes the run's files (not the cached demonstrations) and starts over.
    fresh = run(smoke(out, run_dir, takeover_steps=8, fresh=True))
    printed = capsys.readouterr().out
    assert "--fresh: deleted checkpoint.pt, metrics.jsonl, summary.json, settings.json" in printed
    assert "new run in" in printed
    assert (demos.stat().st_ino, demos.stat().st_mtime_ns) == demos_stamp
    assert fresh["config"]["takeover_steps"] == 8
    settings = json.loads((run_dir / "settings.json").read_text())
    assert settings["variant"] == "drift-dagger-takeover_steps=8"
    # Same experiment as the first again, from scratch: the same run, bit for bit.
    run(smoke(out, run_dir, fresh=True))
    rerun = list(read_metrics(run_dir / "metrics.jsonl"))
    assert [r["loss"] for r in rerun] == [json.loads(line)["loss"] for line in metrics.splitlines()]


def _command(out: Path, run_dir: Path, algo: str, *display: str) -> list[str]:
    return [
        sys.executable,
        str(REPOSITORY / "examples" / "dagger.py"),
        f"--algo={algo}",
        "--preset=smoke",
        f"--out={out}",
        f"--run-dir={run_dir}",
        "--threads=1",
        "--online-iterations=5",
        *(display or ("--videos=0", "--no-plots", "--no-progress")),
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
@pytest.mark.parametrize(
    "algo",
    ["drift-dagger", "drift-dagger-lora-sched", "drift-dagger-qr", "drift-dagger-mplo",
     "drift-dagger-dsr", "qlora-dagger"],
)  # fmt: skip
def test_killed_run_resumes_to_the_same_dataset(out, tmp_path, algo):
    if algo == "qlora-dagger":
        require_torchao()
    env = dict(os.environ)
    whole = tmp_path / "whole"
    subprocess.run(_command(out, whole, algo), check=True, env=env, capture_output=True)

    killed = tmp_path / "killed"
    # killed during the online phase, twice
    kills = kill_during_online(_command(out, killed, algo), env, killed, deadline_s=240)
    assert kills >= 1
    # The last part runs with other display options: they do not block the resume.
    display = ("--progress", "--plots", "--videos=1")
    done = subprocess.run(
        _command(out, killed, algo, *display), env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"resuming {killed}: after online iteration" in done.stdout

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
    wa = torch.load(whole / "checkpoint.pt", weights_only=False)["trainer"]["policy"]
    wb = torch.load(killed / "checkpoint.pt", weights_only=False)["trainer"]["policy"]
    assert wa.keys() == wb.keys()
    for name, tensor in wa.items():
        torch.testing.assert_close(wb[name], tensor, rtol=0, atol=0, msg=name)


def test_successes_first_films_the_last_evaluations_successes_first(tmp_path):
    from drift_experiments.videos import film_seeds
    from drift_policy.dagger import MetricsLog

    def settings(choice: str, videos: int = 2) -> Settings:
        return smoke(tmp_path, tmp_path / "run", videos=videos, video_choice=choice)

    assert film_seeds(settings("successes-first")) == [200_000, 200_001]  # no metrics yet
    log = MetricsLog(tmp_path / "run" / "metrics.jsonl")
    seeds = [200_000, 200_001]
    log.append({"stage": "offline", "eval_seeds": seeds, "eval_successes": [True, False]})
    log.append({"stage": "online", "eval_seeds": seeds, "eval_successes": [False, True]})
    # Every seed is a candidate, the last evaluation's successes first.
    assert film_seeds(settings("successes-first", videos=1)) == [200_001, 200_000]
    assert film_seeds(settings("first", videos=1)) == [200_000]


@pytest.mark.slow
def test_successes_first_keeps_what_it_says(out, tmp_path, capsys):
    """Smoke episodes (48 steps) are too short to succeed: successes-first films every seed,
    keeps the first failure to make up the count and deletes the other."""
    run_dir = tmp_path / "run"
    run(smoke(out, run_dir, videos=1, video_choice="successes-first"))
    printed = capsys.readouterr().out
    assert "eval_seed200000.mp4: failure" in printed and "eval_seed200001.mp4: failure" in printed
    assert "kept eval_seed200000.mp4: 0 of 2 filmed episodes succeeded" in printed
    assert [p.name for p in (run_dir / "videos").iterdir()] == ["eval_seed200000.mp4"]


class _RunsCodeWhenUnpickled:
    """An object whose unpickling would create a file: what a hostile checkpoint carries."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_checkpoint_holding_other_objects_is_refused_unloaded(out, tmp_path):
    """Resuming loads tensors and plain containers only: a run folder whose checkpoint holds
    any other object is refused with an error naming it, and the object's code never runs."""
    from drift_policy import CheckpointError

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    marker = tmp_path / "code-ran"
    torch.save({"state": {}, "payload": _RunsCodeWhenUnpickled(marker)}, run_dir / "checkpoint.pt")
    with pytest.raises(CheckpointError, match=r"checkpoint\.pt is not a checkpoint this package"):
        run(smoke(out, run_dir))
    assert not marker.exists()


def test_a_folder_recorded_before_the_rank_policies_is_the_same_experiment(tmp_path):
    # settings.json of a run from before the rank policies holds neither rank_policy nor
    # final_share (nor lr_warmup_steps); it ran the uniform rank without a warmup, so its
    # folder resumes and renders as this run's.
    from drift_experiments.run_folder import OtherExperimentError, check_same_experiment

    settings = Settings(algo="drift-dagger", preset="smoke", config=PRESETS["smoke"])
    experiment = settings.experiment()
    older = dict(experiment["settings"])
    del older["rank_policy"], older["final_share"], older["lr_warmup_steps"]
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    document = {"experiment": {**experiment, "settings": older}}
    (tmp_path / "settings.json").write_text(json.dumps(document))
    check_same_experiment(tmp_path, experiment)
    # Another policy than the uniform one it ran is another experiment.
    relative = dataclasses.replace(PRESETS["smoke"], rank_policy="relative")
    other = dataclasses.replace(settings, config=relative).experiment()
    with pytest.raises(OtherExperimentError, match=r"settings.rank_policy.*'uniform', 'relative'"):
        check_same_experiment(tmp_path, other)
