"""The paper sweeps (drift_experiments.sweep and .paper): every table's rows reach the loop's
config, the job runner (one core per run, never more runs than cores, launches recorded),
--report-only on a small fake results tree with the exact markdown cells, the Expert row on
the learners' seeds, and a real two-row sweep at the smoke preset that runs, resumes and
renders, with the seed bands checked on what it wrote."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import pytest
import tyro

import drift_envs
from drift_envs.data import EpisodeDataset
from drift_experiments import build, paper, sweep
from drift_experiments.settings import parse_settings
from drift_policy.dagger import MetricsLog, read_metrics, seeds
from drift_policy.dagger.resume import ADDED_SETTINGS
from tests.optional import require_torchao

REPOSITORY = Path(__file__).resolve().parents[2]


def parse_sweep(argv: list[str]) -> sweep.SweepSettings:
    return tyro.cli(sweep.SweepSettings, args=argv)


# -- the rows reach the config -------------------------------------------------------------


def _config(flags: list[str]):
    return build.dagger_config(parse_settings(flags), r_max=128, cos_threshold=0.9)


def test_every_row_reaches_the_config_and_only_shared_runs_share_a_folder():
    tables = paper.TABLES
    planned = {
        name: sweep.plan(sweep.SweepSettings(table=name, preset="cpu", seeds=1), table)
        for name, table in tables.items()
    }
    folders: dict[Path, set[tuple]] = {}
    for by_task in planned.values():
        for task, rows in by_task.items():
            for (run,) in rows:
                config = _config(run.flags)
                intent = (config.algo, config.decay, config.tau, config.r_min, task)
                folders.setdefault(run.folder, set()).add(intent)
                assert run.folder.parent.name == f"{task}-state-cpu", run.folder
                assert config.eval_split == "test" and config.seed == 0
    # A folder holds one computation, whatever tables ask for it.
    assert all(len(intents) == 1 for intents in folders.values()), folders

    def intent(table: str, key: str, task: str = "pick_place") -> tuple:
        run = next(r for (r,) in planned[table][task] if r.row.key == key)
        config = _config(run.flags)
        return config.algo, config.decay, config.tau, config.r_min, run.folder.name

    # The decay rows: the six decays at the preset's r_min (16 of r_max 128), and HG.
    assert intent("decay", "linear")[:4] == ("drift-dagger", "linear", 0.5, 16)
    assert intent("decay", "exp-0.1")[:4] == ("drift-dagger", "exponential", 0.1, 16)
    assert intent("decay", "sig-0.1")[:4] == ("drift-dagger", "sigmoid", 0.1, 16)
    assert intent("decay", "hg")[0] == "hg-dagger"
    # Two decays never share a folder; the same variant from two tables does.
    decay_folders = {intent("decay", k)[4] for k in tables["decay"].row_keys()}
    assert len(decay_folders) == 7
    # The paper's D(RR) (sigmoid, tau 0.5) is not drift-dagger's default (no decay).
    assert intent("decay", "sig-0.5")[4] == "drift-dagger-decay=sigmoid-s0"
    assert intent("benchmark", "d-rr")[1:3] == ("none", 0.5)
    assert intent("benchmark", "d-rr")[4] == "drift-dagger-s0"
    # r_min as fractions of r_max: 128/32 .. 128/4, each with the paper's schedule; r_max/8 is
    # the preset's own 16, so that row is the decay table's Sig. 0.5 run.
    assert [intent("rmin", k)[3] for k in ("r1of32", "r1of16", "r1of8", "r1of4")] == [4, 8, 16, 32]
    assert intent("rmin", "r1of8")[4] == "drift-dagger-decay=sigmoid-s0"
    assert intent("rmin", "r1of32")[4] == "drift-dagger-r_min=1of32-decay=sigmoid-s0"
    assert intent("microwave-rmin", "r1of4", "microwave")[4] == (
        "drift-dagger-r_min=1of4-decay=sigmoid-s0"
    )
    # The appendix: D is the paper's D(RR) (the decay table's Sig. 0.5 run), FPMO is
    # drift-dagger's default (the benchmark's D(RR) run); the variants run the sigmoid decay.
    assert intent("appendix", "d")[1:] == intent("decay", "sig-0.5")[1:]
    assert intent("appendix", "fpmo") == intent("benchmark", "d-rr")
    assert intent("appendix", "fpmo")[1] == "none"
    for key, algo in [("qr", "drift-dagger-qr"), ("mplo", "drift-dagger-mplo"),
                      ("dsr", "drift-dagger-dsr"), ("qlora", "qlora-dagger")]:  # fmt: skip
        assert intent("appendix", key) == (algo, "sigmoid", 0.5, 16, f"{algo}-s0")
    assert set(planned["benchmark"]) == {"pick_place", "microwave"}
    rmin_labels = [r.row.label for (r,) in planned["rmin"]["pick_place"]]
    assert rmin_labels[0] == "r_max/32 = 4 (paper 64)"


def test_cpu_large_scales_the_fractions():
    table = paper.TABLES["rmin"]
    (rows,) = sweep.plan(
        sweep.SweepSettings(table="rmin", preset="cpu-large", seeds=2), table
    ).values()
    names = [[run.folder.name for run in row] for row in rows]
    # r_max 512: 16, 32, 64 (the preset's own r_max/8), 128.
    assert [row[0].row.label.split(" (")[0] for row in rows][:4] == [
        "r_max/32 = 16", "r_max/16 = 32", "r_max/8 = 64", "r_max/4 = 128",
    ]  # fmt: skip
    assert names[2] == ["drift-dagger-decay=sigmoid-s0", "drift-dagger-decay=sigmoid-s1"]
    assert names[0][1] == "drift-dagger-r_min=1of32-decay=sigmoid-s1"


def test_the_setup_line_describes_each_presets_observations_and_task_sizes():
    """The line above each table says what the learner saw and the sizes of the task's own
    preset (the paper's microwave runs 75 demonstrations and 35 bootstrapping epochs)."""
    assert sweep.our_setup("cpu", "pick_place").endswith(", state observations")
    pixels = sweep.our_setup("cpu-pixels", "pick_place")
    assert pixels.endswith(
        "the arm camera's 96 x 96 image (84 x 84 crops) and agent_pos through a GroupNorm CNN "
        "of widths (16, 32)"
    )
    assert "state observations" not in pixels
    microwave = sweep.our_setup("paper", "microwave")
    assert microwave.startswith("75 demonstrations, 35 bootstrapping epochs, 100 online")
    assert microwave.endswith("through a ResNet-18 with GroupNorm")
    assert sweep.our_setup("paper", "pick_place").startswith("100 demonstrations, 100 ")
    # The occluded task from pixels has its own sizes at cpu-pixels; pick and place keeps 20.
    occluded = sweep.our_setup("cpu-pixels", "occluded")
    assert occluded.startswith("50 demonstrations, 50 bootstrapping epochs, 60 online")
    assert pixels.startswith("20 demonstrations, 50 bootstrapping epochs, 40 online")


def test_bad_arguments_are_refused():
    with pytest.raises(SystemExit):
        parse_sweep(["tables-of-contents"])
    with pytest.raises(SystemExit):
        parse_sweep(["decay", "--preset", "gpu"])
    with pytest.raises(KeyError, match="no row 'sigmoid'"):
        args = parse_sweep(["decay", "--rows", "hg,sigmoid"])
        sweep.selected_rows(args, paper.TABLES["decay"])


# -- the job runner ------------------------------------------------------------------------


def _probe_job(folder: Path, code: str, name: str = "probe"):
    """A child that prints its CPU affinity, sleeps, and writes ``result.json``."""
    result = folder / "result.json"
    script = (
        "import json, os, sys, time\n"
        "print('cores', sorted(os.sched_getaffinity(0)), 'omp', os.environ['OMP_NUM_THREADS'])\n"
        f"{code}\n"
        f"open({str(result)!r}, 'w').write(json.dumps({{'ok': True}}))\n"
    )
    return sweep.Job(name, ["-c", script], folder, result, result.is_file)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two usable cores")
def test_jobs_run_side_by_side_each_on_its_own_core_and_record_how_they_ran(tmp_path):
    jobs = [_probe_job(tmp_path / f"j{i}", "time.sleep(1.5)") for i in range(3)]
    jobs.append(_probe_job(tmp_path / "bad", "sys.exit(3)", name="bad"))
    failed = sweep.run_jobs(jobs, 2, say=lambda _: None)
    assert [job.name for job in failed] == ["bad"]
    cores = sweep.usable_cores()[:2]
    launches = []
    for job in jobs:
        (launch,) = [json.loads(line) for line in (job.folder / "launches.jsonl").open()]
        launches.append(launch)
        log = (job.folder / "reproduce.log").read_text()
        assert f"cores [{launch['core']}] omp 1" in log  # pinned to its one core
        assert launch["jobs"] == 2 and launch["core"] in cores
        assert len(launch["loadavg_start"]) == 3 and len(launch["loadavg_end"]) == 3
    assert [launch["returncode"] for launch in launches] == [0, 0, 0, 3]
    # The result files of the finished jobs carry their launches.
    assert json.loads(jobs[0].result.read_text())["launches"] == [launches[0]]
    # The first two ran at the same time, on the two cores.
    assert {launches[0]["core"], launches[1]["core"]} == set(cores)
    start = datetime.fromisoformat(launches[1]["started"])
    assert start < datetime.fromisoformat(launches[0]["ended"])
    # A rerun starts only what is not done.
    assert [j.name for j in sweep.run_jobs(jobs, 2, say=lambda _: None)] == ["bad"]
    assert len((jobs[0].folder / "launches.jsonl").read_text().splitlines()) == 1
    assert len((jobs[3].folder / "launches.jsonl").read_text().splitlines()) == 2


def test_a_terminated_sweep_stops_its_runs_and_records_how_they_ended(tmp_path):
    """SIGTERM to a sweep (``kill``, a scheduler's time limit) stops its running children
    before it exits: left running, they would go on writing to run folders that the next
    sweep resumes."""
    pid_file = tmp_path / "child.pid"
    job = _probe_job(
        tmp_path / "j", f"open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(120)"
    )
    code = (
        "from pathlib import Path\n"
        "from drift_experiments import sweep\n"
        f"job = sweep.Job('probe', {job.command!r}, Path({str(job.folder)!r}), "
        f"Path({str(job.result)!r}), lambda: False)\n"
        "sweep.run_jobs([job], 1, say=lambda _: None)\n"
    )
    runner = subprocess.Popen([sys.executable, "-c", code], cwd=REPOSITORY)
    child = None
    try:
        deadline = time.monotonic() + 60
        while not (pid_file.is_file() and pid_file.read_text()):
            assert time.monotonic() < deadline and runner.poll() is None, "the job never started"
            time.sleep(0.1)
        child = int(pid_file.read_text())
        runner.send_signal(signal.SIGTERM)
        assert runner.wait(timeout=30) == 128 + signal.SIGTERM
        with pytest.raises(ProcessLookupError):
            os.kill(child, 0)  # stopped, and reaped by the sweep
        child = None
        (launch,) = [json.loads(line) for line in (job.folder / "launches.jsonl").open()]
        assert launch["returncode"] == -signal.SIGTERM
    finally:
        runner.kill()
        if child is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(child, signal.SIGKILL)


def test_launch_records_name_repository_paths_relatively():
    from drift_experiments.provenance import relative_to_repository

    assert relative_to_repository(REPOSITORY / "examples" / "dagger.py") == "examples/dagger.py"
    assert relative_to_repository("/elsewhere/runs") == "/elsewhere/runs"  # not ours to shorten
    assert relative_to_repository("-m") == "-m" and relative_to_repository("runs") == "runs"


def test_never_more_runs_than_cores(tmp_path):
    job = _probe_job(tmp_path / "j", "pass")
    cores = len(sweep.usable_cores())
    for count in (0, cores + 1):
        with pytest.raises(SystemExit, match="--jobs must be between 1 and"):
            sweep.run_jobs([job], count, say=lambda _: None)
    assert not job.folder.exists()  # refused before anything started


# -- --report-only on a fake results tree ----------------------------------------------------


def _fake_run(
    folder: Path, experiment: dict, sr: float, successes: list, durations: list, **figures
) -> None:
    """A finished run folder as a DAgger run leaves it, as far as the tables read it: settings,
    two metrics lines (the last with the final evaluation) and a summary."""
    folder.mkdir(parents=True)
    variant = folder.name.rsplit("-s", 1)[0]
    settings = {"variant": variant, "experiment": experiment}
    (folder / "settings.json").write_text(json.dumps(settings))
    eval_seeds = [200_000 + k for k in range(len(successes))]
    log = MetricsLog(folder / "metrics.jsonl")
    epoch1 = {} if figures.get("epoch1") is None else {"mbt_s": figures["epoch1"]}
    log.append({"stage": "offline", "epoch": 1, "loss": 1.0, **epoch1})
    final = {"eval_successes": successes, "eval_durations": durations, "eval_split": "test"}
    log.append({"stage": "online", "iteration": 2, **final, "eval_seeds": eval_seeds})
    summary = {
        "final_success_rate": sr, "eval_split": "test", "eval_seeds": eval_seeds,
        "offline_epochs": 2, "online_iterations": 2, "labels_total": figures.get("nel", 0),
        "ct_s": figures.get("ct", 0.0), "mbt_offline_s": figures.get("off"),
        "mbt_online_s": figures.get("on"), "mbt_all_s": figures.get("all"),
    }  # fmt: skip
    (folder / "summary.json").write_text(json.dumps(summary))


def _planned(argv: list[str]) -> dict:
    """``{(row key, seed): PlannedRun}`` of a command line, on pick and place."""
    args = parse_sweep(argv)
    planned = sweep.plan(args, paper.TABLES[args.table])
    return {(r.row.key, r.seed): r for row in planned["pick_place"] for r in row}


def _cells(markdown: str, label: str, table: int = 0) -> list[str]:
    """The cells of the row ``label`` in the ``table``-th table of a document (0: the first;
    the mbt tables' machine-speed check below them is 1)."""
    tables = [block for block in markdown.split("\n\n") if block.startswith("|")]
    (line,) = [line for line in tables[table].splitlines() if line.startswith(f"| {label} |")]
    return [cell.strip() for cell in line.strip("|").split("|")]


def test_report_only_renders_the_decay_table_from_a_fake_tree(tmp_path, capsys):
    argv = ["decay", "--preset=smoke", "--seeds=2", "--rows=hg,linear,cosine", "--report-only"]
    argv.append(f"--out={tmp_path}")
    runs = _planned(argv)
    group = tmp_path / "pick_place-state-smoke"
    assert runs["linear", 1].folder == group / "drift-dagger-decay=linear-s1"
    T, F = True, False
    for (key, seed), sr, successes, durations, off, on, overall, epoch1 in [
        (("hg", 0), 1.0, [T, T], [30, 40], 0.100, 0.050, 0.080, 0.100),
        (("hg", 1), 0.5, [T, F], [30, 48], 0.120, 0.070, 0.100, 0.120),
        (("linear", 0), 0.5, [T, F], [30, 48], 0.090, 0.040, 0.060, 0.090),
        (("linear", 1), 0.0, [F, F], [48, 48], 0.110, 0.040, 0.080, 0.130),
    ]:
        run = runs[key, seed]
        figures = {"off": off, "on": on, "all": overall, "epoch1": epoch1}
        experiment = run.experiment
        if (key, seed) == ("hg", 1):  # recorded before the rank policies: the same experiment
            older = {k: v for k, v in experiment["settings"].items() if k not in ADDED_SETTINGS}
            experiment = {**experiment, "settings": older}
        _fake_run(run.folder, experiment, sr, successes, durations, **figures)
    # Cosine: s0 started but did not finish; s1's folder holds another experiment (an older
    # preset): neither is averaged in.
    cosine = runs["cosine", 0].folder
    cosine.mkdir()
    MetricsLog(cosine / "metrics.jsonl").append({"stage": "offline"})
    other = {**runs["cosine", 1].experiment}
    other["settings"] = {**other["settings"], "offline_epochs": 99}
    _fake_run(runs["cosine", 1].folder, other, 1.0, [T, T], [10, 10], off=9.0, on=9.0, all=9.0)
    # A run of another variant in the same group is in no row.
    tau = group / "drift-dagger-decay=linear-tau=0.1-s0"
    _fake_run(tau, runs["linear", 0].experiment, 1.0, [T, T], [10, 10], off=9.0, on=9.0, all=9.0)

    markdown = sweep.reproduce(parse_sweep(argv))
    assert (tmp_path / "tables" / "decay-smoke.md").read_text() == markdown
    assert _cells(markdown, "Function") == [
        "Function", "seeds", "SR", "SR (paper)",
        "MBT offline (ms)", "÷ HG", "paper: s (÷ HG)",
        "MBT online (ms)", "÷ HG", "paper: s (÷ HG)",
        "MBT all (ms)", "÷ HG", "paper: s (÷ HG)",
    ]  # fmt: skip
    # HG: SR 1.0 and 0.5 (sample std 0.354); MBT offline 100 and 120 ms (sample std 14.1).
    assert _cells(markdown, "HG") == [
        "HG", "2/2", "0.75 ± 0.35", "1.0", "110.0 ± 14.1", "1.00", "0.27 (1.00)",
        "60.0 ± 14.1", "1.00", "0.27 (1.00)", "90.0 ± 14.1", "1.00", "0.27 (1.00)",
    ]  # fmt: skip
    # Linear: ratios of the means to HG's: 100 / 110, 40 / 60, 70 / 90; the paper's 0.26 / 0.27.
    assert _cells(markdown, "Linear") == [
        "Linear", "2/2", "0.25 ± 0.35", "0.96", "100.0 ± 14.1", "0.91", "0.26 (0.96)",
        "40.0 ± 0.0", "0.67", "0.22 (0.81)", "70.0 ± 14.1", "0.78", "0.25 (0.93)",
    ]  # fmt: skip
    assert _cells(markdown, "Cosine") == [
        "Cosine", "0/2 (s0 incomplete, s1 other experiment)", "missing", "1.0", "missing", "-",
        "0.26 (0.96)", "missing", "-", "0.22 (0.81)", "missing", "-", "0.25 (0.93)",
    ]  # fmt: skip
    # The machine-speed check: each run's first epoch, and its MBTs over that epoch. HG: epoch
    # 1 of 100 and 120 ms; offline 100 / 100 and 120 / 120, online 50 / 100 and 70 / 120,
    # all 80 / 100 and 100 / 120. Linear: epoch 1 of 90 and 130 ms (mean 110, as HG's);
    # offline 90 / 90 and 110 / 130, online 40 / 90 and 40 / 130, all 60 / 90 and 80 / 130.
    assert _cells(markdown, "Function", table=1) == [
        "Function", "epoch 1 (ms)", "÷ HG",
        "MBT offline ÷ epoch 1", "MBT online ÷ epoch 1", "MBT all ÷ epoch 1",
    ]  # fmt: skip
    assert _cells(markdown, "HG", table=1) == [
        "HG", "110.0 ± 14.1", "1.00", "1.00 ± 0.00", "0.54 ± 0.06", "0.82 ± 0.02",
    ]  # fmt: skip
    assert _cells(markdown, "Linear", table=1) == [
        "Linear", "110.0 ± 28.3", "1.00", "0.92 ± 0.11", "0.38 ± 0.10", "0.64 ± 0.04",
    ]  # fmt: skip
    assert _cells(markdown, "Cosine", table=1) == [
        "Cosine", "missing", "-", "missing", "missing", "missing",
    ]  # fmt: skip
    assert "Machine-speed check: epoch 1 is each run's first bootstrapping epoch" in markdown
    assert "Evaluation: the test seeds 200000-200001 (2 episodes)" in markdown
    assert "sample standard deviation (ddof 1) over the seeds" in markdown
    assert "Cosine: s0 incomplete, s1 other experiment" in markdown
    assert "9000.0" not in markdown  # neither the tau=0.1 variant nor the other experiment
    assert markdown in capsys.readouterr().out


def test_report_only_renders_the_benchmark_with_msd_both_ways_and_the_expert(tmp_path):
    argv = ["benchmark", "--preset=smoke", "--seeds=2", "--task=pick_place"]
    argv += ["--rows=expert,hg,d-rr,bc", "--report-only", f"--out={tmp_path}"]
    runs = _planned(argv)
    T, F = True, False
    for (key, seed), sr, successes, durations, nel, ct in [
        (("hg", 0), 2 / 3, [T, T, F], [100, 200, 500], 4000, 300.0),
        (("hg", 1), 2 / 3, [T, F, T], [300, 500, 100], 5000, 340.0),
        (("d-rr", 0), 1.0, [T, T, T], [100, 100, 100], 4000, 280.0),
        (("d-rr", 1), 1.0, [T, T, T], [100, 100, 100], 4000, 300.0),
    ]:
        run = runs[key, seed]
        _fake_run(run.folder, run.experiment, sr, successes, durations, nel=nel, ct=ct)
    expert = tmp_path / "expert" / "pick_place-test-2-max48.json"
    expert.parent.mkdir()
    expert.write_text(json.dumps({"final_success_rate": 0.5, "eval_successes": [T, F],
                                  "eval_durations": [40, 48], "eval_seeds": [200_000, 200_001],
                                  "settings": {"split": "test"}}))  # fmt: skip
    markdown = sweep.reproduce(parse_sweep(argv))
    assert (tmp_path / "tables" / "benchmark-smoke-pick_place.md").is_file()
    assert "### MVS pick and place" in markdown and "### MVS microwave" not in markdown
    # MSD over the pooled final-evaluation episodes of both seeds: successes 100, 200, 300,
    # 100 (175 +- 95.7 steps); all six (283.3 +- 183.5, the failures at the 500-step cap).
    assert _cells(markdown, "HG") == [
        "HG", "2/2", "0.67 ± 0.00", "1.00", "1.75 ± 0.96", "2.83 ± 1.83", "2.54 ± 0.23",
        "0.450 ± 0.071", "3.26", "320 ± 28", "1.00", "3.30 (1.00)",
    ]  # fmt: skip
    assert _cells(markdown, "D(RR)") == [
        "D(RR)", "2/2", "1.00 ± 0.00", "1.00", "1.00 ± 0.00", "1.00 ± 0.00", "2.73 ± 0.50",
        "0.400 ± 0.000", "3.21", "290 ± 14", "0.91", "2.91 (0.88)",
    ]  # fmt: skip
    # The expert: one evaluation (no spread over seeds); one success of 40 steps.
    assert _cells(markdown, "Expert") == [
        "Expert", "-", "0.50", "0.92", "0.40", "0.44 ± 0.06", "3.03 ± 0.69", "-", "-", "-",
        "-", "-",
    ]  # fmt: skip
    assert _cells(markdown, "BC")[1:3] == ["0/2 (s0 missing, s1 missing)", "missing"]


# -- the Expert row ------------------------------------------------------------------------


@pytest.mark.slow
def test_the_expert_row_counts_durations_as_the_learners_evaluation(tmp_path, capsys):
    import gymnasium as gym

    import drift_envs
    from drift_experiments.expert import ExpertSettings, evaluate_expert
    from drift_policy.dagger import RolloutConfig, run_rollout

    out = tmp_path / "expert.json"
    result = evaluate_expert(ExpertSettings(episodes=2, out=str(out)))
    assert result["eval_seeds"] == [200_000, 200_001]  # the test split, as the learners'
    # The library's own expert rollouts on the same seeds: same outcomes, same step counts.
    env = gym.make(drift_envs.TASKS["pick_place"], obs_type="state")
    expert = drift_envs.make_expert(env)
    config = RolloutConfig(obs_names={}, obs_horizon=1)
    episodes = [run_rollout(env, s, "expert", config, expert=expert) for s in (200_000, 200_001)]
    assert result["eval_durations"] == [len(e) for e in episodes]
    assert result["eval_successes"] == [e.success for e in episodes] == [True, True]
    assert all(d < 500 for d in result["eval_durations"])
    assert result["final_duration_success_mean"] == sum(result["eval_durations"]) / 2
    # Cached: the same settings are read back, other settings run again.
    capsys.readouterr()
    assert evaluate_expert(ExpertSettings(episodes=2, out=str(out))) == result
    assert "cached" in capsys.readouterr().out
    capped = evaluate_expert(ExpertSettings(episodes=2, max_episode_steps=20, out=str(out)))
    assert capped["eval_successes"] == [False, False] and capped["eval_durations"] == [20, 20]
    assert capped["final_duration_success_mean"] is None
    assert capped["final_duration_all_mean"] == 20.0


# -- a real sweep ----------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two usable cores")
def test_a_two_row_smoke_sweep_runs_resumes_and_renders(tmp_path, capsys):
    argv = [
        "decay",
        "--preset=smoke",
        "--seeds=1",
        "--jobs=2",
        "--rows=hg,linear",
        f"--out={tmp_path}",
    ]
    markdown = sweep.reproduce(parse_sweep(argv))
    group = tmp_path / "pick_place-state-smoke"
    runs = {"HG": group / "hg-dagger-s0", "Linear": group / "drift-dagger-decay=linear-s0"}
    cores = set()
    for label, folder in runs.items():
        summary = json.loads((folder / "summary.json").read_text())
        (launch,) = summary["launches"]
        assert launch["returncode"] == 0 and launch["jobs"] == 2
        assert summary["sessions"][0]["cpus"] == [launch["core"]]  # pinned, as the run saw it
        assert summary["sessions"][0]["torch_threads"] == 1
        # Provenance: the run's own record and the launch's name the code and the machine;
        # the command names no absolute path of this machine.
        for record in (summary["sessions"][0], launch["provenance"]):
            assert record["versions"]["torch"] and record["cpu"] and "commit" in record
            assert set(record["cpu_id"]) == {"family", "model", "vector"}
        assert launch["command"][1:3] == ["-m", "drift_experiments"]
        assert not any(str(REPOSITORY) in part for part in launch["command"])
        cores.add(launch["core"])
        cells = _cells(markdown, label)
        assert cells[1] == "1/1" and cells[2] == f"{summary['final_success_rate']:.2f}"
        assert cells[4] == f"{summary['mbt_offline_s'] * 1e3:.1f}"
        records = list(read_metrics(folder / "metrics.jsonl"))
        # The seed bands, on what the run did: online rollouts in seed 0's online band, the
        # evaluations on the test seeds, nothing on the validation seeds.
        online = [r["rollout_seed"] for r in records if r["stage"] == "online"]
        assert online == [seeds.online_seed(0, 1), seeds.online_seed(0, 2)]
        evaluated = {s for r in records for s in r.get("eval_seeds", [])}
        assert evaluated == set(seeds.evaluation_seeds("test", 2))
    assert len(cores) == 2  # side by side, one core each
    hg, linear = (json.loads((runs[k] / "summary.json").read_text()) for k in ("HG", "Linear"))
    ratio = linear["mbt_offline_s"] / hg["mbt_offline_s"]
    assert _cells(markdown, "Linear")[5] == f"{ratio:.2f}"
    # The demonstrations both runs trained on: seeds in the demonstration band only.
    demos = EpisodeDataset.open(
        tmp_path / "demos" / f"pick_place-state-2-max48-envs{drift_envs.__version__}.zarr"
    )
    demo_seeds = [demos[i].attrs["seed"] for i in range(len(demos))]
    assert demo_seeds == [0, 1] and max(demo_seeds) < seeds.DEMO_LIMIT
    train = set(demo_seeds) | {seeds.online_seed(0, j) for j in (1, 2)}
    assert not train & set(seeds.evaluation_seeds("validation", 2))
    assert not train & set(seeds.evaluation_seeds("test", 2))

    # The same command again: nothing runs, the same table.
    capsys.readouterr()
    assert sweep.reproduce(parse_sweep(argv)) == markdown
    assert "2 of 2 jobs already finished; running 0" in capsys.readouterr().out
    # An unfinished run (its summary gone) is resumed, not restarted, and records both launches.
    metrics = (runs["HG"] / "metrics.jsonl").read_text()
    (runs["HG"] / "summary.json").unlink()
    again = sweep.reproduce(parse_sweep(argv))
    assert "1 of 2 jobs already finished; running 1" in capsys.readouterr().out
    assert "resuming" in (runs["HG"] / "reproduce.log").read_text()
    assert (runs["HG"] / "metrics.jsonl").read_text() == metrics  # nothing trained again
    assert len(json.loads((runs["HG"] / "summary.json").read_text())["launches"]) == 2
    assert _cells(again, "HG")[:5] == _cells(markdown, "HG")[:5]


# -- the appendix table ----------------------------------------------------------------------


def test_report_only_renders_the_appendix_with_ratios_to_d(tmp_path):
    argv = ["appendix", "--preset=smoke", "--seeds=2", "--report-only", f"--out={tmp_path}"]
    runs = _planned(argv)
    group = tmp_path / "pick_place-state-smoke"
    # D is drift-dagger with the sigmoid decay, FPMO drift-dagger's default (no decay).
    assert runs["d", 0].folder == group / "drift-dagger-decay=sigmoid-s0"
    assert runs["fpmo", 1].folder == group / "drift-dagger-s1"
    assert runs["qr", 0].folder == group / "drift-dagger-qr-s0"
    assert runs["qlora", 1].folder == group / "qlora-dagger-s1"
    T, F = True, False
    for (key, seed), sr, successes, off, on, overall in [
        (("d", 0), 1.0, [T, T], 0.100, 0.050, 0.080),
        (("d", 1), 1.0, [T, T], 0.120, 0.070, 0.100),
        (("qr", 0), 1.0, [T, T], 0.220, 0.100, 0.160),
        (("qr", 1), 0.5, [T, F], 0.240, 0.140, 0.200),
    ]:
        run = runs[key, seed]
        figures = {"off": off, "on": on, "all": overall, "epoch1": off}
        _fake_run(run.folder, run.experiment, sr, successes, [30, 48], **figures)
    markdown = sweep.reproduce(parse_sweep(argv))
    assert (tmp_path / "tables" / "appendix-smoke.md").read_text() == markdown
    assert _cells(markdown, "Method") == [
        "Method", "seeds", "SR", "SR (paper)",
        "MBT offline (ms)", "÷ D", "paper: s (÷ D)",
        "MBT online (ms)", "÷ D", "paper: s (÷ D)",
        "MBT all (ms)", "÷ D", "paper: s (÷ D)",
    ]  # fmt: skip
    assert _cells(markdown, "D") == [
        "D", "2/2", "1.00 ± 0.00", "1.0", "110.0 ± 14.1", "1.00", "0.26 (1.00)",
        "60.0 ± 14.1", "1.00", "0.22 (1.00)", "90.0 ± 14.1", "1.00", "0.24 (1.00)",
    ]  # fmt: skip
    # QR: 230 / 110, 120 / 60, 180 / 90 of D's means; the paper's 0.55 / 0.26, 0.33 / 0.22.
    assert _cells(markdown, "QR") == [
        "QR", "2/2", "0.75 ± 0.35", "1.0", "230.0 ± 14.1", "2.09", "0.55 (2.12)",
        "120.0 ± 28.3", "2.00", "0.33 (1.50)", "180.0 ± 28.3", "2.00", "0.47 (1.96)",
    ]  # fmt: skip
    assert _cells(markdown, "DSR")[:7] == [
        "DSR", "0/2 (s0 missing, s1 missing)", "missing", "0.0", "missing", "-", "0.26 (1.00)",
    ]  # fmt: skip
    assert [_cells(markdown, label)[0] for label in ("FPMO", "MPLO", "QLoRA")] == [
        "FPMO", "MPLO", "QLoRA",
    ]  # fmt: skip
    assert _cells(markdown, "Method", table=1)[2] == "÷ D"
    assert _cells(markdown, "QR", table=1)[1:3] == ["230.0 ± 14.1", "2.09"]
    assert "D: `drift-dagger --decay sigmoid` (the paper's D(RR))" in markdown
    assert "FPMO: `drift-dagger` with no decay, its default" in markdown
    assert "÷ D: the ratio of the mean to D's on the same task and preset" in markdown
    assert "QLoRA starts with LoRA adapters of rank r_max on its NF4 base" in markdown


# -- the rank-policy table -------------------------------------------------------------------


def test_report_only_renders_the_rank_policies_with_time_ratios_to_hg(tmp_path):
    argv = ["rank-policies", "--preset=smoke", "--seeds=2", "--report-only", f"--out={tmp_path}"]
    runs = _planned(argv)
    group = tmp_path / "pick_place-state-smoke"
    # The uniform row is drift-dagger's default run (the benchmark's D(RR)); the others differ
    # from it by the rank policy alone.
    assert runs["uniform", 0].folder == group / "drift-dagger-s0"
    assert runs["relative", 1].folder == group / "drift-dagger-rank_policy=relative-s1"
    assert runs["energy", 0].folder == group / "drift-dagger-rank_policy=energy-s0"
    assert runs["hg", 1].folder == group / "hg-dagger-s1"
    for key in ("relative", "energy"):
        config = _config(runs[key, 0].flags)
        assert (config.algo, config.decay, config.rank_policy) == ("drift-dagger", "none", key)
    T, F = True, False
    for (key, seed), sr, successes, ct, off, on, overall in [
        (("hg", 0), 1.0, [T, T], 100.0, 0.100, 0.080, 0.090),
        (("hg", 1), 1.0, [T, T], 140.0, 0.120, 0.100, 0.110),
        (("relative", 0), 0.5, [T, F], 90.0, 0.100, 0.060, 0.080),
        (("relative", 1), 1.0, [T, T], 102.0, 0.120, 0.080, 0.100),
    ]:
        run = runs[key, seed]
        figures = {"ct": ct, "off": off, "on": on, "all": overall, "epoch1": off}
        _fake_run(run.folder, run.experiment, sr, successes, [30, 48], **figures)
    markdown = sweep.reproduce(parse_sweep(argv))
    assert (tmp_path / "tables" / "rank-policies-smoke.md").read_text() == markdown
    assert _cells(markdown, "Rank policy") == [
        "Rank policy", "seeds", "SR", "CT (s)", "÷ HG", "MBT offline (ms)", "÷ HG",
        "MBT online (ms)", "÷ HG", "MBT all (ms)", "÷ HG",
    ]  # fmt: skip
    assert _cells(markdown, "HG") == [
        "HG", "2/2", "1.00 ± 0.00", "120 ± 28", "1.00", "110.0 ± 14.1", "1.00",
        "90.0 ± 14.1", "1.00", "100.0 ± 14.1", "1.00",
    ]  # fmt: skip
    # CT 96 / 120; online 70 / 90; all 90 / 100: each stage divided by HG's own.
    assert _cells(markdown, "D(RR) relative") == [
        "D(RR) relative", "2/2", "0.75 ± 0.35", "96 ± 8", "0.80", "110.0 ± 14.1", "1.00",
        "70.0 ± 14.1", "0.78", "90.0 ± 14.1", "0.90",
    ]  # fmt: skip
    assert _cells(markdown, "D(RR) uniform")[1:5] == [
        "0/2 (s0 missing, s1 missing)", "missing", "missing", "-",
    ]  # fmt: skip
    assert _cells(markdown, "Rank policy", table=1)[2] == "÷ HG"
    assert _cells(markdown, "D(RR) relative", table=1)[1:3] == ["110.0 ± 14.1", "1.00"]
    assert "CT: cumulative training time (training compute only), in s" in markdown
    assert "the same full-rank step in every row" in markdown
    assert "The paper: the uniform rank only" in markdown


@pytest.mark.slow
def test_the_appendix_table_runs_every_variant_at_the_smoke_preset(tmp_path):
    require_torchao()
    jobs = min(2, len(os.sched_getaffinity(0)))
    argv = ["appendix", "--preset=smoke", "--seeds=1", f"--jobs={jobs}", f"--out={tmp_path}"]
    markdown = sweep.reproduce(parse_sweep(argv))
    group = tmp_path / "pick_place-state-smoke"
    folders = {
        "D": ("drift-dagger-decay=sigmoid-s0", "drift-dagger", "sigmoid"),
        "QR": ("drift-dagger-qr-s0", "drift-dagger-qr", "sigmoid"),
        "FPMO": ("drift-dagger-s0", "drift-dagger", "none"),
        "MPLO": ("drift-dagger-mplo-s0", "drift-dagger-mplo", "sigmoid"),
        "DSR": ("drift-dagger-dsr-s0", "drift-dagger-dsr", "sigmoid"),
        "QLoRA": ("qlora-dagger-s0", "qlora-dagger", "sigmoid"),
    }
    d = json.loads((group / folders["D"][0] / "summary.json").read_text())
    for label, (name, algo, decay) in folders.items():
        summary = json.loads((group / name / "summary.json").read_text())
        assert summary["config"]["algo"] == algo and summary["config"]["decay"] == decay
        records = list(read_metrics(group / name / "metrics.jsonl"))
        assert [r["rank"] for r in records if r["stage"] == "online"] == [8, 8]  # r_min
        cells = _cells(markdown, label)
        assert cells[1] == "1/1" and cells[2] == f"{summary['final_success_rate']:.2f}"
        assert cells[4] == f"{summary['mbt_offline_s'] * 1e3:.1f}"
        assert cells[5] == f"{summary['mbt_offline_s'] / d['mbt_offline_s']:.2f}"
