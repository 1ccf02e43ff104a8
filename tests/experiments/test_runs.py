"""examples/dagger.py end to end on the smoke preset: every algorithm, the metrics file, the
summary, pixel observations, resuming (a run killed with SIGKILL and restarted; display
options that do not block a resume; --fresh), and the command line itself."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import drift_envs
from drift_envs.data import EpisodeDataset
from drift_policy.dagger import read_metrics
from tests.dagger.helpers import load_example
from tests.envs.helpers import EXAMPLES


def demo_cache(out: Path, name: str) -> Path:
    """Where examples/dagger.py caches demonstrations (keyed on drift_envs' version)."""
    return out / "demos" / f"{name}-envs{drift_envs.__version__}.zarr"


ALGOS = ("bc", "hg-dagger", "drift-dagger", "drift-dagger-lora", "drift-dagger-lora-sched")
FULL_RANK = 64  # the smoke U-Net (16, 32, 64): its largest layer's rank


@pytest.fixture(scope="module")
def dagger():
    return load_example("dagger")


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    """One OUT folder per module: the smoke demonstrations are collected once."""
    return tmp_path_factory.mktemp("runs")


def smoke_args(dagger, out: Path, run_dir: Path, algo: str = "drift-dagger", **extra):
    fields = {"videos": 0, "plots": False, "progress": False, "threads": 1, **extra}
    return dagger.Args(algo=algo, preset="smoke", out=str(out), run_dir=str(run_dir), **fields)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_smoke_preset_runs_every_algorithm(dagger, out, tmp_path, algo, capsys):
    run_dir = tmp_path / algo
    summary = dagger.main(smoke_args(dagger, out, run_dir, algo))
    records = list(read_metrics(run_dir / "metrics.jsonl"))
    preset = dagger.PRESETS["smoke"]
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

    # The figures are printed once, as one key/value table (no markdown table).
    printed = capsys.readouterr().out
    assert printed.count("cumulative training time (s)") == 1 and "|" not in printed
    assert "evaluating the learner alone: 2 episodes on the test seeds 200000-200001" in printed


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["hg-dagger", "drift-dagger"])
def test_pixel_observations_through_the_loop(dagger, out, tmp_path, algo):
    run_dir = tmp_path / "pixels"
    args = smoke_args(dagger, out, run_dir, algo, obs="pixels_agent_pos")
    summary = dagger.main(args)
    store = EpisodeDataset.open(run_dir / "online.zarr")
    assert len(store) == 2 and store.env_kwargs["width"] == 16
    frames = store.read(0, "observations/pixels/viewpoint")
    assert frames.shape == (store.lengths[0], 16, 16, 3) and frames.dtype == np.uint8
    assert frames.std() > 0  # real images, not blanks
    demos = EpisodeDataset.open(demo_cache(out, "pick_place-pixels_agent_pos-16px-2-max48"))
    assert demos[0].observation("pixels/viewpoint").shape[1:] == (16, 16, 3)
    records = list(read_metrics(run_dir / "metrics.jsonl"))
    assert all(np.isfinite(r["loss"]) for r in records) and len(records) == 4
    # The policy read the image: its checkpoint holds the image encoder's weights.
    weights = torch.load(run_dir / "checkpoint.pt", weights_only=False)["trainer"]["policy"]
    assert any(".viewpoint." in name or "image" in name for name in weights)
    assert summary["final_eval_episodes"] == 2
    if algo == "drift-dagger":
        assert records[-1]["rank"] == 8


@pytest.mark.slow
def test_outputs_videos_and_plots(dagger, out, tmp_path, capsys):
    run_dir = tmp_path / "run"
    dagger.main(smoke_args(dagger, out, run_dir, videos=1, plots=True))
    video = run_dir / "videos" / "eval_seed200000.mp4"
    assert video.stat().st_size > 1000
    for name in ("success_vs_labels", "batch_time", "loss", "rank"):
        png = run_dir / "plots" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert "writing 1 evaluation videos" in printed and "eval_seed200000.mp4" in printed


@pytest.mark.slow
def test_finished_runs_resume_with_other_display_options_and_fresh_starts_over(
    dagger, out, tmp_path, capsys
):
    run_dir = tmp_path / "run"
    first = dagger.main(smoke_args(dagger, out, run_dir, videos=1))
    metrics = (run_dir / "metrics.jsonl").read_text()
    files = {path.name: path.read_bytes() for path in run_dir.iterdir() if path.is_file()}
    video = run_dir / "videos" / "eval_seed200000.mp4"
    filmed_at_the_end = imageio.mimread(video)
    video.unlink()
    demos = demo_cache(out, "pick_place-state-2-max48")
    demos_stamp = (demos.stat().st_ino, demos.stat().st_mtime_ns)
    capsys.readouterr()

    # Display options and --threads are not settings: the finished run is recognised.
    again = dagger.main(
        smoke_args(dagger, out, run_dir, progress=True, plots=True, videos=1, threads=2)
    )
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
        dagger.main(smoke_args(dagger, out, run_dir, takeover_steps=8))

    # --fresh deletes the run's files (not the cached demonstrations) and starts over.
    fresh = dagger.main(smoke_args(dagger, out, run_dir, takeover_steps=8, fresh=True))
    printed = capsys.readouterr().out
    assert "--fresh: deleted checkpoint.pt, metrics.jsonl, summary.json, settings.json" in printed
    assert "new run in" in printed
    assert (demos.stat().st_ino, demos.stat().st_mtime_ns) == demos_stamp
    assert fresh["config"]["takeover_steps"] == 8
    settings = json.loads((run_dir / "settings.json").read_text())
    assert settings["variant"] == "drift-dagger-takeover_steps=8"
    # Same experiment as the first again, from scratch: the same run, bit for bit.
    dagger.main(smoke_args(dagger, out, run_dir, fresh=True))
    rerun = list(read_metrics(run_dir / "metrics.jsonl"))
    assert [r["loss"] for r in rerun] == [json.loads(line)["loss"] for line in metrics.splitlines()]


def _command(out: Path, run_dir: Path, algo: str, *display: str) -> list[str]:
    return [
        sys.executable,
        str(EXAMPLES / "dagger.py"),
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
@pytest.mark.parametrize("algo", ["drift-dagger", "drift-dagger-lora-sched"])
def test_killed_run_resumes_to_the_same_dataset(out, tmp_path, algo):
    env = {**os.environ, "PYTHONPATH": str(EXAMPLES.parent)}
    whole = tmp_path / "whole"
    subprocess.run(_command(out, whole, algo), check=True, env=env, capture_output=True)

    killed = tmp_path / "killed"
    kills = 0
    for wait_lines in (3, 5):  # killed during the online phase, twice
        proc = subprocess.Popen(
            _command(out, killed, algo),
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


# -- the command line ----------------------------------------------------------------------


@pytest.mark.parametrize("script", ["dagger", "collect_demos", "plot_results"])
def test_every_option_has_help_text_and_its_default(script):
    module = load_example(script)
    parser = module.cli.build_parser(module.Args, "test")
    actions = [a for a in parser._actions if a.dest != "help"]
    assert len(actions) == len(module.dataclasses.fields(module.Args))
    for action in actions:
        assert action.help and len(action.help) > 20, action.dest
        if action.option_strings:  # options show their default; positionals have none
            assert "(default: " in action.help, action.dest
    if script == "dagger":
        help_text = module.cli.build_parser(
            module.Args, "test", {n: module._preset_values(n) for n in module.OVERRIDES}
        ).format_help()
        expected = (
            "(default: the preset's: smoke 8, cpu 16, paper 256, demo 16, cpu-large 1/8, "
            "cpu-pixels 16)"
        )
        assert expected in (" ".join(help_text.split()))
    if script == "collect_demos":
        video = next(a for a in actions if a.dest == "video")
        assert "a count, not a path" in video.help


def test_help_answers_without_importing_torch_or_mujoco():
    code = (
        f"import sys, runpy\nsys.path.insert(0, {str(EXAMPLES)!r})\n"
        f"sys.argv = ['dagger.py', '--help']\n"
        f"try:\n    runpy.run_path({str(EXAMPLES / 'dagger.py')!r}, run_name='__main__')\n"
        "except SystemExit:\n    pass\n"
        "heavy = ('torch', 'mujoco', 'gymnasium', 'drift_policy', 'drift_envs', 'matplotlib')\n"
        "print(sorted(m for m in heavy if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "--r-min" in result.stdout and result.stdout.strip().endswith("[]")


def test_flags_reach_the_config_and_the_run_name(dagger):
    argv = [
        "--preset=cpu", "--decay=exponential", "--tau=0.1", "--r-min=1/8", "--demos=7",
        "--gate-cos=0.95", "--gate-distance=0.2", "--gate-on=motions", "--takeover-steps=24",
        "--eval-split=validation", "--offline-epochs=3", "--online-iterations=4",
        "--online-epochs=0.5", "--eval-episodes=6",
    ]  # fmt: skip
    args = dagger.parse_args(argv)
    assert args.r_min == Fraction(1, 8) and args.demos == 7
    experiment = dagger.resolve(args)
    assert experiment.settings.demos == 7 and experiment.eval_split == "validation"
    config = dagger.dagger_config(experiment, r_max=128, gate_cos=0.95)
    assert (config.decay, config.tau, config.r_min, config.takeover_steps) == (
        "exponential", 0.1, 16, 24,
    )  # fmt: skip
    assert config.gate.cos_threshold == 0.95 and config.gate.distance_threshold == 0.2
    assert config.gate_reference == "agent_pos" and config.eval_split == "validation"
    assert (config.offline_epochs, config.online_iterations, config.online_epochs) == (3, 4, 0.5)
    assert config.eval_episodes == 6 and config.batch_size == 64  # the preset's
    assert dagger.variant_name(args) == (
        "drift-dagger-demos=7-offline_epochs=3-online_iterations=4-online_epochs=0.5-"
        "eval_episodes=6-decay=exponential-tau=0.1-r_min=1of8-gate_cos=0.95-"
        "gate_distance=0.2-gate_on=motions-takeover_steps=24-eval_split=validation"
    )
    # A flag that repeats the preset's value changes nothing; two decays never share a folder.
    same = dagger.parse_args(["--preset=cpu", "--decay=sigmoid", "--r-min=16"])
    assert dagger.run_folder(same) == dagger.run_folder(dagger.parse_args(["--preset=cpu"]))
    decays = ["linear", "cosine", "sigmoid", "exponential", "none"]
    folders = {dagger.run_folder(dagger.parse_args([f"--decay={d}"])) for d in decays}
    assert len(folders) == 5
    # --decay none is "no schedule", not "not set"; --gate-distance inf turns the test off.
    off = dagger.resolve(dagger.parse_args(["--decay=none", "--gate-distance=inf"]))
    assert off.settings.decay == "none" and off.settings.gate_distance is None
    # The paper's gate: the cosine rule and, unless asked for, no distance test.
    paper = dagger.resolve(dagger.parse_args(["--gate-mode=paper"]))
    assert paper.settings.gate_distance is None
    assert dagger.dagger_config(paper, 128, 0.999).gate.distance_threshold is None
    with pytest.raises(SystemExit):
        dagger.parse_args(["--r-min=3/2"])
    with pytest.raises(SystemExit):
        dagger.parse_args(["--preset=cpu-huge"])


@pytest.mark.parametrize(
    ("preset", "r_max", "r_min"),
    [("smoke", 64, 8), ("demo", 128, 16), ("cpu", 128, 16), ("cpu-large", 512, 64),
     ("cpu-pixels", 128, 16), ("paper", 2048, 256)],
)  # fmt: skip
def test_show_config_prints_the_resolved_configuration(dagger, preset, r_max, r_min, capsys):
    shown = dagger.main(dagger.parse_args([f"--preset={preset}", "--show-config", "--seed=2"]))
    printed = json.loads(capsys.readouterr().out)
    assert printed == shown
    settings = dagger.as_json(dagger.PRESETS[preset])
    assert printed["experiment"]["settings"] == settings and printed["experiment"]["seed"] == 2
    assert printed["r_max"] == r_max and printed["dagger_config"]["r_min"] == r_min
    config = printed["dagger_config"]
    assert config["offline_epochs"] == settings["offline_epochs"] and config["seed"] == 2
    if settings["gate_mode"] == "paper":  # the rule needs the demonstrations: said, not run
        assert config["gate"]["cos_threshold"].startswith("paper rule")
    else:
        assert config["gate"]["cos_threshold"] == settings["gate_cos"]
    obs = settings["obs"]
    assert printed["run_dir"] == f"runs/pick_place-{obs}-{preset}/drift-dagger-s2"


def test_presets_are_checked_when_defined(dagger):
    cpu = dagger.PRESETS["cpu"]
    with pytest.raises(TypeError, match="decya"):
        dagger.Preset(**{**dagger.dataclasses.asdict(cpu), "decya": "linear"})  # misspelt
    with pytest.raises(TypeError, match="decay"):
        dagger.dataclasses.replace(cpu, decay="step")
    with pytest.raises(TypeError, match="down_dims"):
        dagger.dataclasses.replace(cpu, down_dims=[32, 64])
    with pytest.raises(ValueError, match="r_min"):
        dagger.dataclasses.replace(cpu, r_min=Fraction(3, 2))
    with pytest.raises(ValueError, match="tau"):
        dagger.dataclasses.replace(cpu, decay="exponential", tau=None)


def test_the_written_choices_match_the_libraries(dagger):
    import typing

    import drift_envs
    from drift_policy.dagger import ALGORITHMS

    dagger.check_choices()
    assert set(typing.get_args(dagger.Algo)) == set(ALGORITHMS)
    assert set(typing.get_args(dagger.Task)) == set(drift_envs.TASKS)
