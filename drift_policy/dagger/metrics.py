"""Metrics of a DAgger run: one JSON line per offline epoch and per online iteration, a
training-time clock, and the summary of a finished run.

Every line has ``stage`` ("offline" or "online"), ``epoch`` or ``iteration``, the batch times,
loss, rank and trainable parameters of that stage unit, and the running totals: cumulative
training time (``ct_s``), expert labels (``labels_offline``, ``labels_online``), online
rollouts, interventions. Lines with an evaluation carry ``eval_success_rate``,
``eval_duration_mean`` and ``eval_duration_std`` (and the per-seed outcomes).

The file is appended line by line (flushed and fsynced); a resumed run first cuts it back to
the number of lines its checkpoint counted (:meth:`MetricsLog.truncate`), so a run killed
between writing a line and checkpointing never repeats that line.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch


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


class TrainClock:
    """Wall-clock seconds of training compute only, synchronised on CUDA.

    ``with clock.batch():`` around one optimizer step (and its EMA update) adds to the batch
    times of the current stage; ``with clock.extra():`` around other training compute (a rank
    change) adds to the total only.
    """

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.total = 0.0
        self.batch_times: list[float] = []

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    class _Span:
        def __init__(self, clock: TrainClock, is_batch: bool) -> None:
            self.clock, self.is_batch = clock, is_batch

        def __enter__(self) -> None:
            self.clock._sync()
            self.start = time.perf_counter()

        def __exit__(self, *exc: object) -> None:
            self.clock._sync()
            elapsed = time.perf_counter() - self.start
            self.clock.total += elapsed
            if self.is_batch:
                self.clock.batch_times.append(elapsed)

    def batch(self) -> TrainClock._Span:
        return TrainClock._Span(self, True)

    def extra(self) -> TrainClock._Span:
        return TrainClock._Span(self, False)

    def take_batch_times(self) -> list[float]:
        times, self.batch_times = self.batch_times, []
        return times


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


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
        "final_duration_mean": final.get("eval_duration_mean"),
        "final_duration_std": final.get("eval_duration_std"),
        "final_eval_episodes": len(final.get("eval_successes", [])) or None,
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
