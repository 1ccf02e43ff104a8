"""Metrics of a DAgger run: one JSON line per offline epoch and per online iteration, the
training figures of such a unit (:class:`UnitFigures`) and the stopwatch that times them, and
the summary of a finished run.

Every line has ``stage`` ("offline" or "online"), ``epoch`` or ``iteration``, the batch times,
loss, rank and trainable parameters of that stage unit, and the running totals: cumulative
training time (``ct_s``), expert labels (``labels_offline``, ``labels_online``), online
rollouts, interventions. Lines with an evaluation carry ``eval_success_rate``, the split and
seeds (``eval_split``, ``eval_seeds``), the per-seed outcomes (``eval_successes``,
``eval_durations``) and the task duration (the paper's MSD, mean and standard deviation) two
ways, named apart:

- ``eval_duration_all_mean`` / ``_std``: over every episode, a failed episode counted at the
  step cap it ran to;
- ``eval_duration_success_mean`` / ``_std``: over the successful episodes only (None when
  none succeeded).

Where the evaluation envs report ``object_pixels`` (the MVS environments with pixel
observations), the line also has ``eval_object_in_view``, the share of the learner's
evaluation steps with the object in view (at least 20 pixels of it in the image it acted on),
and ``eval_object_pixels_mean``, the object's mean pixel count over those steps; lines of
evaluations without the counts have neither key.

Standard deviations here and in the tables are sample standard deviations (``ddof=1``; None
for fewer than two values).

The file is appended line by line (flushed and fsynced); a resumed run first cuts it back to
the number of lines its checkpoint counted (:meth:`MetricsLog.truncate`), so a run killed
between writing a line and checkpointing never repeats that line.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from drift_policy.dagger.world import World


class MetricsLog:
    """Append-only JSON lines at ``path``."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def append(self, record: dict[str, Any]) -> None:
        line = json.dumps(record, allow_nan=False)
        with open(self.path, "a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())

    def read(self) -> list[dict[str, Any]]:
        return list(read_metrics(self.path)) if self.path.exists() else []

    def __len__(self) -> int:
        return len(self.read())

    def truncate(self, num_lines: int) -> None:
        """Keep the first ``num_lines`` complete lines (a torn last line is dropped too)."""
        kept = self.read()[:num_lines] if self.path.exists() else []
        if len(kept) < num_lines:
            raise ValueError(
                f"{self.path} holds {len(kept)} complete lines, the checkpoint counted {num_lines}"
            )
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "w") as f:
            for record in kept:
                f.write(json.dumps(record, allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)


def read_metrics(path: str | os.PathLike[str]) -> Iterator[dict[str, Any]]:
    """The records of a metrics file; a torn last line (killed mid-write) is skipped."""
    with open(path) as f:
        for line in f:
            if not line.endswith("\n"):
                return
            yield json.loads(line)


class Stopwatch:
    """Wall-clock seconds of one span of training compute, synchronised on CUDA (so that
    the kernels the span launched are counted):

        with Stopwatch(device) as watch:
            ...
        watch.seconds
    """

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.seconds = 0.0
        self._start = 0.0

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def __enter__(self) -> Stopwatch:
        self._sync()
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self._sync()
        self.seconds = time.perf_counter() - self._start


@dataclasses.dataclass(frozen=True)
class UnitFigures:
    """The training figures of one unit of a run (an offline epoch or an online iteration).

    The trainer returns one per training pass (this process's figures); the rank changes that
    close the unit add their time (:meth:`plus_change`), and :meth:`over` turns the figures of
    every process into the unit's figures of the run.
    """

    batches: int  # optimizer steps
    batch_time_sum_s: float  # their times (each with its EMA update), summed
    loss: float  # mean training loss over the batches
    change_s: float = 0.0  # rank changes and the switch to online, with their DDP wrapper

    def __post_init__(self) -> None:
        if self.batches < 1:
            raise ValueError(f"UnitFigures: batches must be >= 1, got {self.batches}")
        if not math.isfinite(self.loss):
            raise ValueError(f"UnitFigures: loss must be finite, got {self.loss}")
        for name in ("batch_time_sum_s", "change_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"UnitFigures: {name} must be finite and >= 0, got {value}")

    @property
    def mbt_s(self) -> float:
        """Mean batch training time."""
        return self.batch_time_sum_s / self.batches

    @property
    def train_time_s(self) -> float:
        """The training passes' compute time (the optimizer steps')."""
        return self.batch_time_sum_s

    @property
    def ct_s(self) -> float:
        """What the unit adds to the cumulative training time: its optimizer steps and rank
        changes."""
        return self.batch_time_sum_s + self.change_s

    def plus_change(self, seconds: float) -> UnitFigures:
        """These figures with ``seconds`` more of rank-change compute."""
        return dataclasses.replace(self, change_s=self.change_s + seconds)

    def over(self, world: World) -> UnitFigures:
        """The unit's figures over every process (one collective; every process calls it and
        gets the same): the times of the slowest process (a MAX of the batch times and, apart,
        of the rank changes), the loss averaged over the processes' shards (each process's
        loss is its shard's mean over the same number of batches). One process: itself."""
        if not world.distributed:
            return self
        (batch_sum, change, _), (_, _, loss) = world.max_and_mean(
            [self.batch_time_sum_s, self.change_s, self.loss]
        )
        return UnitFigures(self.batches, batch_sum, loss, change)

    def record(self) -> dict[str, Any]:
        """The unit's fields of a metrics line."""
        return {
            "batches": self.batches,
            "batch_time_sum_s": self.batch_time_sum_s,
            "mbt_s": self.mbt_s,
            "loss": self.loss,
            "train_time_s": self.train_time_s,
        }


@dataclasses.dataclass(frozen=True)
class DurationStats:
    """Mean and sample standard deviation of some episodes' durations (steps)."""

    episodes: int
    mean: float | None  # None: no episode
    std: float | None  # None: fewer than two episodes


@dataclasses.dataclass(frozen=True)
class TaskDurations:
    """The paper's MSD two ways: over every episode and over the successful ones."""

    all: DurationStats  # failed episodes counted at the step cap they ran to
    success: DurationStats


def _stats(values: Sequence[float]) -> DurationStats:
    array = np.asarray(values, dtype=np.float64)
    mean = float(array.mean()) if array.size else None
    std = float(array.std(ddof=1)) if array.size > 1 else None
    return DurationStats(int(array.size), mean, std)


def task_durations(durations: Sequence[int], successes: Sequence[bool]) -> TaskDurations:
    """MSD over all episodes and over the successful ones, from per-episode outcomes."""
    if len(durations) != len(successes):
        raise ValueError(
            f"task_durations: {len(durations)} durations but {len(successes)} success flags"
        )
    kept = [d for d, ok in zip(durations, successes, strict=True) if ok]
    return TaskDurations(all=_stats(durations), success=_stats(kept))


def duration_fields(durations: Sequence[int], successes: Sequence[bool], prefix: str) -> dict:
    """``{prefix}duration_all_mean`` etc.: the four MSD numbers under their record names."""
    msd = task_durations(durations, successes)
    return {
        f"{prefix}duration_all_mean": msd.all.mean,
        f"{prefix}duration_all_std": msd.all.std,
        f"{prefix}duration_success_mean": msd.success.mean,
        f"{prefix}duration_success_std": msd.success.std,
    }


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The run's summary: final evaluation, labels, cumulative training time and the mean
    batch training time per stage (weighted by batches)."""
    if not records:
        raise ValueError("summarize: no metrics records")
    offline = [r for r in records if r["stage"] == "offline"]
    online = [r for r in records if r["stage"] == "online"]
    evals = [r for r in records if r.get("eval_success_rate") is not None]
    last = records[-1]

    def weighted(rows: list[dict[str, Any]]) -> tuple[float, int]:
        total = sum(r["batch_time_sum_s"] for r in rows)
        count = sum(r["batches"] for r in rows)
        return total, count

    off_t, off_n = weighted(offline)
    on_t, on_n = weighted(online)
    final = evals[-1] if evals else {}
    summary = {
        "algo": last.get("algo"),
        "final_success_rate": final.get("eval_success_rate"),
        **duration_fields(
            final.get("eval_durations", []), final.get("eval_successes", []), "final_"
        ),
        "final_eval_episodes": len(final.get("eval_successes", [])) or None,
        "eval_split": final.get("eval_split"),
        "eval_seeds": final.get("eval_seeds"),
        "labels_offline": last["labels_offline"],
        "labels_online": last["labels_online"],
        "labels_total": last["labels_offline"] + last["labels_online"],
        "ct_s": last["ct_s"],
        "ct_offline_s": sum(r["train_time_s"] for r in offline),
        "ct_online_s": sum(r["train_time_s"] for r in online),
        "mbt_offline_s": off_t / off_n if off_n else None,
        "mbt_online_s": on_t / on_n if on_n else None,
        "mbt_all_s": (off_t + on_t) / (off_n + on_n) if off_n + on_n else None,
        "batches_offline": off_n,
        "batches_online": on_n,
        "online_iterations": len(online),
        "offline_epochs": len(offline),
        "interventions": last.get("interventions_total", 0),
        "online_successes": last.get("online_successes", 0),
        "online_failures": last.get("online_failures", 0),
        "final_rank": last.get("rank"),
        "final_trainable": last.get("trainable"),
        "evaluations": [
            {
                "stage": r["stage"],
                "index": r.get("iteration", r.get("epoch")),
                "success_rate": r["eval_success_rate"],
                "labels_total": r["labels_offline"] + r["labels_online"],
            }
            for r in evals
        ],
    }
    for key, value in summary.items():
        if isinstance(value, float) and not math.isfinite(value):
            summary[key] = None
    return summary
