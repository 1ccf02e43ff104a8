"""The one settings object of a DAgger experiment, from the command line to the loop.

:class:`Settings` holds what defines a run (algorithm, task, preset, seed, evaluation split,
device, demonstrations, and the :class:`~drift_experiments.presets.RunConfig` that starts as
the preset's) and :class:`Output` where and how it runs (folders, threads, videos, plots),
which are not part of the experiment and may differ between the parts of a resumed run.

:func:`parse_settings` reads a command line with tyro: ``--preset`` picks the configuration
instance the flags start from, so ``--help`` shows that preset's values as the defaults.
Nothing here imports torch or MuJoCo.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import typing
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import tyro

from drift_experiments.presets import PRESETS, RunConfig, check_types, preset_for

# Written out so that --help needs no import of torch or MuJoCo; a test keeps them equal to
# drift_policy.dagger.ALGORITHMS, drift_experiments.tasks.TASKS (drift_envs.TASKS and
# robosuite_drift.TASKS) and PRESETS.
Algo = Literal[
    "bc",
    "hg-dagger",
    "drift-dagger",
    "drift-dagger-lora",
    "drift-dagger-lora-sched",
    "drift-dagger-qr",
    "drift-dagger-mplo",
    "drift-dagger-dsr",
    "qlora-dagger",
]
Task = Literal["pick_place", "microwave", "occluded", "lift", "can"]
PresetName = Literal["smoke", "demo", "cpu", "cpu-large", "cpu-pixels", "paper"]
Split = Literal["validation", "test"]
VideoChoice = Literal["first", "successes-first"]


@dataclasses.dataclass(frozen=True)
class Output:
    """Where and how a run runs: not part of the experiment (a resumed run may change them)."""

    out: str = "runs"
    """root folder of the runs and the cached demonstrations (OUT/demos)"""
    run_dir: str | None = None
    """the run's folder (None: OUT/TASK-OBS-PRESET/VARIANT-sSEED)"""
    threads: int | None = None
    """torch CPU threads (None: torch's default); recorded in the summary's sessions"""
    videos: int = 2
    """how many learner-only evaluation episodes to write as mp4 at the end (a count; for a
    finished run, filmed from its checkpoint)"""
    video_choice: VideoChoice = "first"
    """which evaluation seeds to film: the first ones, or the final evaluation's successful
    episodes first (then its failures)"""
    plots: bool = True
    """draw the run's plots into RUN/plots at the end"""
    progress: bool = True
    """show progress bars"""
    fresh: bool = False
    """delete this run's checkpoint, metrics, online data, videos and plots (not the cached
    demonstrations) and start over"""
    show_config: bool = False
    """print the resolved configuration as JSON and exit"""

    def __post_init__(self) -> None:
        check_types(self)
        if self.videos < 0:
            raise ValueError(f"Output.videos must be >= 0, got {self.videos}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"Output.threads must be >= 1, got {self.threads}")


@dataclasses.dataclass(frozen=True)
class Settings:
    """Everything a DAgger experiment needs, checked when constructed.

    Two runs with equal settings apart from :attr:`output` compute the same thing.
    """

    algo: Algo = "drift-dagger"
    """the algorithm (drift_policy.dagger.ALGORITHMS)"""
    task: Task = "pick_place"
    """the task: an MVS task (drift_envs.TASKS), or robosuite's lift or can (robosuite_drift,
    in its own environment: make venv-robosuite)"""
    preset: PresetName = "cpu"
    """the configuration the other flags start from (--show-config prints it resolved)"""
    seed: int = 0
    """training seed: initial weights, batches, sampling and the online rollouts' seeds"""
    eval_split: Split = "test"
    """evaluation seeds: test (200000 + k, the reported ones) or validation (100000 + k, for
    choices made while developing)"""
    device: str = "auto"
    """torch device; auto: CUDA when present, else the CPU"""
    demos_path: str | None = None
    """an existing demonstration dataset to use (None: collected into OUT/demos)"""
    config: tyro.conf.OmitArgPrefixes[RunConfig] = PRESETS["cpu"]
    """data, network, loop and gate settings (the preset's, with the flags applied)"""
    output: tyro.conf.OmitArgPrefixes[Output] = Output()
    """where and how the run runs"""

    def __post_init__(self) -> None:
        check_types(self)
        if self.seed < 0:
            raise ValueError(f"Settings.seed must be >= 0, got {self.seed}")
        if not self.device:
            raise ValueError("Settings.device must name a torch device or 'auto', got ''")

    @property
    def obs(self) -> str:
        return self.config.obs

    @property
    def preset_config(self) -> RunConfig:
        """The preset's own configuration for this task (before any flag)."""
        return preset_for(self.preset, self.task)

    def variant_name(self) -> str:
        """The algorithm and every setting that differs from the preset's, an unset decay
        counted as the algorithm's default (the observations are in the group folder's
        name)."""
        preset = _resolved(self.preset_config, self.algo)
        config, parts = self.resolved_config, [self.algo]
        for field in dataclasses.fields(RunConfig):
            value = getattr(config, field.name)
            if field.name != "obs" and value != getattr(preset, field.name):
                parts.append(f"{field.name}={_token(value)}")
        if self.eval_split != "test":
            parts.append(f"eval_split={self.eval_split}")
        if self.demos_path is not None:
            parts.append(f"demos_path={Path(self.demos_path).stem}")
        return "-".join(parts)

    def run_folder(self) -> Path:
        """``OUT/TASK-OBS-PRESET/VARIANT-sSEED``, or ``--run-dir``."""
        if self.output.run_dir is not None:
            return Path(self.output.run_dir)
        group = f"{self.task}-{self.obs}-{self.preset}"
        return Path(self.output.out) / group / f"{self.variant_name()}-s{self.seed}"

    def experiment(self) -> dict[str, Any]:
        """What defines the run, as its folder's settings.json records it."""
        return {
            "algo": self.algo,
            "task": self.task,
            "obs": self.obs,
            "preset": self.preset,
            "seed": self.seed,
            "device": self.device,
            "eval_split": self.eval_split,
            "demos_path": self.demos_path,
            "settings": as_json(self.resolved_config),
        }

    @property
    def resolved_config(self) -> RunConfig:
        """The configuration with an unset decay replaced by the algorithm's default (what
        settings.json records and the run reads)."""
        return _resolved(self.config, self.algo)


# Each algorithm's decay where none is given: drift_policy.dagger's Algorithm.default_decay,
# written here because parsing a command line does not import torch (a test checks they agree).
DEFAULT_DECAY: dict[str, str] = {"drift-dagger": "none"}  # the others: "sigmoid"


def default_decay(algo: str) -> str:
    return DEFAULT_DECAY.get(algo, "sigmoid")


def _resolved(config: RunConfig, algo: str) -> RunConfig:
    if config.decay is not None:
        return config
    return dataclasses.replace(config, decay=default_decay(algo))  # type: ignore[arg-type]


def _token(value: Any) -> str:
    if isinstance(value, Fraction):
        return f"{value.numerator}of{value.denominator}"
    if isinstance(value, tuple):
        return "x".join(_token(v) for v in value)
    return "none" if value is None else str(value)


def as_json(value: Any) -> Any:
    """Dataclasses, tuples and fractions as JSON values (a fraction as "1/8")."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    return json.loads(json.dumps(value, default=str))


def parse_settings(
    argv: Sequence[str] | None = None, prog: str | None = None, description: str | None = None
) -> Settings:
    """The settings of a command line: ``--preset`` (and ``--task``, for presets that differ
    by task) choose the configuration instance the other flags override. Bad values exit
    with the flag's name and the reason, as any parse error does."""
    first = argparse.ArgumentParser(add_help=False)
    first.add_argument("--preset", default="cpu")
    first.add_argument("--task", default="pick_place")
    known, _ = first.parse_known_args(argv)
    start = {"preset": known.preset, "task": known.task}
    if known.preset not in PRESETS or known.task not in typing.get_args(Task):
        start = {}  # tyro names the bad choice
    else:
        start["config"] = preset_for(known.preset, known.task)
    default = Settings(**start)
    try:
        return tyro.cli(
            Settings,
            default=default,
            args=argv,
            prog=prog,
            description=description,
        )
    except (TypeError, ValueError) as error:  # a field's own check
        raise SystemExit(f"{prog or 'dagger'}: {error}") from None
