"""Regenerate one of the paper's tables: run (or resume) its sweep, then write the table.

Tables (:mod:`drift_experiments.paper` holds their rows and the paper's numbers): ``decay``
(HG and D(RR) with the six decay functions), ``rmin`` (D(RR) with r_min = r_max/32, /16, /8,
/4; HG as the reference of the ratios), ``benchmark`` (Expert, BC, HG, D(L), D(LR), D(RR) on
pick and place and on microwave), ``mbt`` (HG, D(L), D(LR), D(RR)), ``microwave-rmin`` and
``appendix`` (the appendix's variants beside D: QR, FPMO, MPLO, DSR, QLoRA; ratios to D), and
one that is not the paper's: ``rank-policies`` (D(RR) under the uniform, relative and energy
rank policies beside HG: success, CT and batch times).

1. The plan: every row times every seed (0 .. N-1) is one run (``python -m
   drift_experiments`` with the row's flags) in the folder its settings name
   (``OUT/TASK-OBS-PRESET/VARIANT-sSEED``), so the tables share runs (the decay table's
   Sig. 0.5, the benchmark's D(RR) and the rmin table's r_max/8 at the ``cpu`` preset are one
   run). An r_min fraction that comes to the preset's own r_min is not passed, so that run is
   the preset's default one.
2. Unless ``report_only``: the demonstrations are collected once per task, then the runs that
   are not finished run seed by seed (the rows of one seed side by side), ``jobs`` at a time,
   each in its own process pinned to its own core (``os.sched_setaffinity``) with one torch
   thread; never more runs than this process may use cores. Running the same sweep again skips
   finished runs and resumes unfinished ones. Each run's output goes to ``RUN/reproduce.log``;
   how it ran (core, runs at a time, load average at start and end, wall time, exit status,
   the command with paths relative to the repository, and the provenance: git commit, package
   versions, processor) is appended to ``RUN/launches.jsonl`` and, once the run is finished,
   copied into its ``summary.json`` as ``launches``. The benchmark's Expert row is
   :mod:`drift_experiments.expert` on the same evaluation seeds, computed once per task into
   ``OUT/expert/``.
3. The table, as markdown in the paper's layout, our figures beside the paper's and the ratios
   to HG: printed and written to ``OUT/tables/TABLE-PRESET.md``. A run that is not finished is
   shown as missing (never dropped silently, never averaged with another variant).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from fractions import Fraction
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from drift_experiments import build, expert, paper
from drift_experiments.demos import cached_demonstrations
from drift_experiments.presets import PRESETS, RunConfig, parse_rank, preset_for, resolve_rank
from drift_experiments.provenance import provenance, relative_to_repository
from drift_experiments.run_folder import SETTINGS, read_experiment
from drift_experiments.settings import PresetName, Settings, Split, Task, parse_settings

TableName = Literal[
    "decay", "rmin", "benchmark", "mbt", "microwave-rmin", "appendix", "rank-policies"
]
LAUNCHES = "launches.jsonl"
LOG = "reproduce.log"


@dataclasses.dataclass(frozen=True)
class SweepSettings:
    """Which table to regenerate, with how many seeds, how many runs at a time, and where."""

    table: Annotated[TableName, tyro.conf.Positional]
    """the table to regenerate: decay, rmin, benchmark, mbt, microwave-rmin, appendix or
    rank-policies (not the paper's: D(RR) under each rank policy beside HG)"""
    preset: PresetName = "cpu"
    """the preset of every run"""
    seeds: int = 3
    """training seeds per row: 0 .. N-1"""
    jobs: int = 1
    """runs at a time, each pinned to its own core (at most the cores this process may use)"""
    task: Task | None = None
    """run the table on this task only (none: the table's own: pick_place, microwave for
    microwave-rmin, both for benchmark)"""
    rows: str | None = None
    """comma-separated row keys to run and show (none: every row), e.g. hg,linear"""
    eval_split: Split = "test"
    """evaluation seeds of the runs and the expert: test (reported) or validation (for
    choices made while developing)"""
    report_only: bool = False
    """render the table from the runs that exist, without training anything"""
    out: str = "runs"
    """root folder of the runs (as the runs' --out), OUT/expert and OUT/tables"""


# -- the plan ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Job:
    """One child process: a training run or the expert's evaluation."""

    name: str
    command: list[str]  # after the Python interpreter
    folder: Path  # where its log and launch records go
    result: Path  # summary.json (runs) or the expert's JSON file
    is_done: Callable[[], bool]


@dataclasses.dataclass(frozen=True)
class PlannedRun:
    row: paper.Row
    task: str
    seed: int
    flags: list[str]  # the run's command line (python -m drift_experiments FLAGS)
    folder: Path
    settings: RunConfig
    experiment: dict[str, Any]  # as settings.json records it

    def is_same_experiment(self) -> bool:
        """The folder holds no run, or a run of this experiment (the device aside: a table
        may be rendered on another machine than the one that ran it)."""
        if not (self.folder / SETTINGS).is_file():
            return True
        saved = read_experiment(self.folder)
        return {**saved, "device": None} == {**self.experiment, "device": None}

    def is_done(self) -> bool:
        """Finished: a summary of this experiment, of as many epochs and iterations as its
        settings ask."""
        path = self.folder / "summary.json"
        if not path.is_file() or not self.is_same_experiment():
            return False
        summary = json.loads(path.read_text())
        return (
            summary.get("offline_epochs") == self.settings.offline_epochs
            and summary.get("online_iterations") == self.settings.online_iterations
        )

    def job(self) -> Job:
        command = ["-m", "drift_experiments", *self.flags]
        name = f"{self.row.label} s{self.seed} ({self.task})"
        return Job(name, command, self.folder, self.folder / "summary.json", self.is_done)


def _r_max(preset: str, task: str) -> int:
    """The largest layer rank of the preset's network for the task (built on the meta
    device, nothing allocated)."""
    return build.r_max_of(Settings(preset=preset, task=task, config=preset_for(preset, task)))


def _row_flags(row: paper.Row, preset: str, r_max: int) -> tuple[list[str], str]:
    """The row's flags for the preset, and its label: an r_min fraction that comes
    to the preset's own r_min is left out (the run is the preset's default one)."""
    flags, label = list(row.flags), row.label
    if "--r-min" in flags:
        at = flags.index("--r-min")
        rank = resolve_rank(parse_rank(flags[at + 1]), r_max)
        head, _, tail = label.partition(" (")
        label = f"{head} = {rank}" + (f" ({tail}" if tail else "")
        if rank == resolve_rank(PRESETS[preset].r_min, r_max):
            del flags[at : at + 2]
    return flags, label


def selected_rows(args: SweepSettings, table: paper.Table) -> list[paper.Row]:
    if args.rows is None:
        return list(table.rows)
    keys = [k.strip() for k in args.rows.split(",") if k.strip()]
    return [table.row(key) for key in keys]  # KeyError names the table's rows


def tasks_of(args: SweepSettings, table: paper.Table) -> list[str]:
    return [args.task] if args.task is not None else list(table.tasks)


def plan(args: SweepSettings, table: paper.Table) -> dict[str, list[list[PlannedRun]]]:
    """Per task, per row (expert rows excluded), the runs of each seed."""
    planned: dict[str, list[list[PlannedRun]]] = {}
    for task in tasks_of(args, table):
        r_max = _r_max(args.preset, task)
        rows = []
        for row in selected_rows(args, table):
            if row.expert:
                continue
            flags, label = _row_flags(row, args.preset, r_max)
            row_runs = []
            for seed in range(args.seeds):
                command = [*flags, "--preset", args.preset, "--task", task, "--seed", str(seed)]
                command += ["--eval-split", args.eval_split, "--out", args.out]
                command += ["--threads", "1", "--videos", "0", "--no-progress"]
                run_settings = parse_settings(command)
                folder = run_settings.run_folder()
                shown = dataclasses.replace(row, label=label)
                row_runs.append(
                    PlannedRun(
                        shown, task, seed, command, folder, run_settings.config,
                        run_settings.experiment(),
                    )
                )  # fmt: skip
            rows.append(row_runs)
        planned[task] = rows
    return planned


def expert_job(args: SweepSettings, task: str) -> tuple[Job, Path]:
    """The Expert row's evaluation for ``task`` at the preset's evaluation size."""
    preset = PRESETS[args.preset]
    expert_args = expert.ExpertSettings(
        task=task,  # type: ignore[arg-type]
        episodes=preset.eval_episodes,
        split=args.eval_split,
        max_episode_steps=preset.max_episode_steps,
    )
    steps = f"-max{preset.max_episode_steps}" if preset.max_episode_steps else ""
    path = (
        Path(args.out) / "expert" / f"{task}-{args.eval_split}-{preset.eval_episodes}{steps}.json"
    )
    command = ["-m", "drift_experiments.expert", "--task", task, "--episodes"]
    command += [str(preset.eval_episodes), "--split", args.eval_split, "--out", str(path)]
    if preset.max_episode_steps is not None:
        command += ["--max-episode-steps", str(preset.max_episode_steps)]
    wanted = expert_args.defining()
    job = Job(
        f"Expert ({task})",
        command,
        path.parent / path.stem,
        path,
        lambda: expert.cached(path, wanted) is not None,
    )
    return job, path


# -- running the jobs ----------------------------------------------------------------------


def usable_cores() -> list[int]:
    return sorted(os.sched_getaffinity(0))


def _now() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


def record_launch(job: Job, launch: dict[str, Any]) -> None:
    """Append the launch to the job's ``launches.jsonl``; copy them all into its result
    file when it exists (a finished run's summary, the expert's JSON)."""
    job.folder.mkdir(parents=True, exist_ok=True)
    with open(job.folder / LAUNCHES, "a") as f:
        f.write(json.dumps(launch) + "\n")
    if job.result.is_file():
        result = json.loads(job.result.read_text())
        with open(job.folder / LAUNCHES) as f:
            result["launches"] = [json.loads(line) for line in f if line.strip()]
        tmp = job.result.with_name(f".{job.result.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        os.replace(tmp, job.result)


class Running:
    """A job's child process on its core."""

    def __init__(self, job: Job, core: int, jobs: int) -> None:
        self.job, self.core = job, core
        job.folder.mkdir(parents=True, exist_ok=True)
        self.log = open(job.folder / LOG, "a")  # noqa: SIM115 (closed in finish)
        self.launch: dict[str, Any] = {
            "core": core,
            "jobs": jobs,
            "started": _now(),
            "loadavg_start": list(os.getloadavg()),
            "command": [Path(sys.executable).name, *map(relative_to_repository, job.command)],
            "cwd": relative_to_repository(Path.cwd()),
            "provenance": provenance(),
        }
        self.log.write(f"\n=== {self.launch['started']} core {core}: {' '.join(job.command)}\n")
        self.log.flush()
        self.start = time.monotonic()
        environment = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        environment["PYTHONUNBUFFERED"] = "1"
        self.process = subprocess.Popen(
            [sys.executable, *job.command],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=environment,
            preexec_fn=lambda: os.sched_setaffinity(0, {core}),  # in the child, before exec
        )

    def finish(self, returncode: int) -> dict[str, Any]:
        self.launch |= {
            "ended": _now(),
            "loadavg_end": list(os.getloadavg()),
            "wall_s": round(time.monotonic() - self.start, 3),
            "returncode": returncode,
        }
        self.log.write(f"=== {self.launch['ended']} exit {returncode}\n")
        self.log.close()
        record_launch(self.job, self.launch)
        return self.launch


def run_jobs(jobs: list[Job], count: int, say: Callable[[str], None] = print) -> list[Job]:
    """Run ``jobs`` (those not done), ``count`` at a time, one core each; the failed ones."""
    cores = usable_cores()
    if not 1 <= count <= len(cores):
        raise SystemExit(
            f"--jobs must be between 1 and the {len(cores)} cores this process may use "
            f"({cores}), got {count}: each run gets a core of its own"
        )
    pending = [job for job in jobs if not job.is_done()]
    say(f"{len(jobs) - len(pending)} of {len(jobs)} jobs already finished; "
        f"running {len(pending)}, {count} at a time on cores {cores[:count]}")  # fmt: skip
    free, running, failed = list(cores[:count]), [], []
    total = len(pending)
    with _terminate_as_exit():
        try:
            while pending or running:
                while pending and free:
                    job = pending.pop(0)
                    slot = Running(job, free.pop(0), count)
                    running.append(slot)
                    say(f"[{total - len(pending)}/{total}] core {slot.core}: {job.name} "
                        f"(log {job.folder / LOG})")  # fmt: skip
                time.sleep(0.5)
                for slot in [s for s in running if s.process.poll() is not None]:
                    running.remove(slot)
                    free.append(slot.core)
                    launch = slot.finish(slot.process.returncode)
                    done = slot.job.is_done()
                    if not done:
                        failed.append(slot.job)
                    say(f"{'finished' if done else 'FAILED'}: {slot.job.name} in "
                        f"{launch['wall_s']:.0f} s (exit {launch['returncode']})")  # fmt: skip
        finally:
            for slot in running:  # interrupted: stop the children (they resume next time)
                slot.process.terminate()
                slot.finish(slot.process.wait())
    return failed


@contextlib.contextmanager
def _terminate_as_exit() -> Iterator[None]:
    """SIGTERM (``kill``, a scheduler's time limit) raises SystemExit while the jobs run, so
    their children are stopped and recorded; by default it would end this process at once
    and leave them running, still writing to their run folders."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def exit_on(signum: int, _frame: object) -> None:
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, exit_on)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def collect_demonstrations(runs: list[PlannedRun]) -> None:
    """Every demonstration dataset the runs need, collected once (as each run would)."""
    from drift_experiments.demos import demos_path

    seen = set()
    for run in runs:
        run_settings = parse_settings(run.flags)
        path = demos_path(run_settings)
        if path not in seen:
            seen.add(path)
            cached_demonstrations(run_settings, progress=False).close()


# -- the table -----------------------------------------------------------------------------


def _observations(p: RunConfig) -> str:
    if p.obs == "state":
        return "state observations"
    crops = f" ({p.crop} x {p.crop} crops)" if p.crop is not None else ""
    encoder = (
        "a ResNet-18 with GroupNorm"
        if p.image_encoder == "resnet18"
        else f"a GroupNorm CNN of widths {p.image_widths}"
    )
    size = f"{p.image_size} x {p.image_size}"
    return f"the arm camera's {size} image{crops} and agent_pos through {encoder}"


def _decay(p: RunConfig) -> str:
    tau = f" tau {p.tau}" if p.tau is not None else ""
    if p.decay is None:  # each algorithm's default
        return (
            f"D(RR) no decay (full rank offline), D(LR) sigmoid decay{tau}, unless a row names one"
        )
    return f"{p.decay} decay{tau if p.decay in ('sigmoid', 'exponential') else ''}"


def our_setup(preset_name: str, task: str) -> str:
    p = preset_for(preset_name, task)
    r_max = _r_max(preset_name, task)
    r_min = resolve_rank(p.r_min, r_max)
    shown = f"r_max/{p.r_min.denominator} = {r_min}" if isinstance(p.r_min, Fraction) else r_min
    return (
        f"{p.demos} demonstrations, {p.offline_epochs} bootstrapping epochs, "
        f"{p.online_iterations} online iterations x {p.online_epochs:g} passes, U-Net "
        f"{p.down_dims} (r_max {r_max}), r_min {shown}, {_decay(p)}, batch "
        f"{p.batch_size}, lr {p.lr:g}{_warmup(p)}, {p.eval_episodes} evaluation episodes, "
        f"{_observations(p)}"
    )


def _warmup(p: RunConfig) -> str:
    return f" (warmed up over {p.lr_warmup_steps} steps)" if p.lr_warmup_steps else ""


def _load(run: PlannedRun) -> paper.RunResult:
    if not run.is_same_experiment():
        return paper.RunResult(run.seed, run.folder, "other experiment")
    return paper.load_run(run.folder, run.seed)


def render(
    args: SweepSettings, table: paper.Table, planned: dict[str, list[list[PlannedRun]]]
) -> str:
    figures_by_task: dict[str, list[paper.RowFigures]] = {}
    for task, rows in planned.items():
        figures = []
        runs_of = {row_runs[0].row.key: row_runs for row_runs in rows}
        for row in selected_rows(args, table):
            if row.expert:
                _, path = expert_job(args, task)
                figures.append(paper.RowFigures(row, (paper.load_expert(path),)))
                continue
            row_runs = runs_of[row.key]
            loaded = tuple(_load(run) for run in row_runs)
            figures.append(paper.RowFigures(row_runs[0].row, loaded))
        figures_by_task[task] = figures
    setups = {our_setup(args.preset, task) for task in planned}
    context = paper.Context(args.preset, args.seeds, "; ".join(sorted(setups)))
    return paper.render(table, figures_by_task, context)


def table_path(args: SweepSettings, table: paper.Table) -> Path:
    suffix = f"-{args.task}" if args.task is not None and (args.task,) != table.tasks else ""
    split = "" if args.eval_split == "test" else f"-{args.eval_split}"
    return Path(args.out) / "tables" / f"{table.name}-{args.preset}{suffix}{split}.md"


def reproduce(args: SweepSettings) -> str:
    """Run (or resume) the table's sweep unless ``report_only``, then write the table."""
    table = paper.TABLES[args.table]
    if args.seeds < 1:
        raise SystemExit(f"--seeds must be >= 1, got {args.seeds}")
    planned = plan(args, table)
    failed: list[Job] = []
    if not args.report_only:
        runs = [run for rows in planned.values() for row_runs in rows for run in row_runs]
        # Seed by seed, so that the rows of one seed run side by side (on their own cores)
        # and share whatever load the machine has: their times compare fairly.
        runs.sort(key=lambda run: run.seed)
        jobs = [run.job() for run in runs]
        if any(row.expert for row in selected_rows(args, table)):
            jobs += [expert_job(args, task)[0] for task in planned]
        todo = [run for run in runs if not run.is_done()]
        if todo:
            collect_demonstrations(todo)
        failed = run_jobs(jobs, args.jobs)
    markdown = render(args, table, planned)
    path = table_path(args, table)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(markdown)
    print(markdown)
    print(f"wrote {path}")
    if failed:
        names = ", ".join(f"{job.name} (log {job.folder / LOG})" for job in failed)
        raise SystemExit(f"{len(failed)} job(s) did not finish: {names}")
    return markdown
