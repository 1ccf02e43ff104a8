"""Timing helpers shared by the drift_policy benchmarks: interleaved ratios and the machine.

The machines these benchmarks were written on are shared and noisy (the same code can read
1.0x or 1.9x back to back), so a variant is never timed alone: rounds run ``plain, A, plain,
B, ..., plain``, each variant's ratio in a round is its time over the mean of the plain runs
right before and after it, and the tables quote the median over rounds with the 25-75%
spread. On a CPU with one thread the clock is the thread's CPU time (what another process
cannot inflate by taking the core, only by thrashing caches); the wall-clock ratio is kept
beside it.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

Timing = tuple[float, float]  # (wall-clock seconds, CPU seconds of this thread)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(run: Callable[[], object], device: torch.device) -> Timing:
    """(wall-clock seconds, CPU seconds of this thread) of one call."""
    sync(device)
    wall, cpu = time.perf_counter(), time.thread_time()
    run()
    sync(device)
    return time.perf_counter() - wall, time.thread_time() - cpu


def clock_for(device: torch.device) -> int:
    """0: wall clock; 1: this thread's CPU time (a CPU with one torch thread)."""
    return 1 if device.type == "cpu" and torch.get_num_threads() == 1 else 0


def _stats(values: list[float]) -> dict[str, float]:
    q = statistics.quantiles(values, n=4) if len(values) > 1 else [values[0]] * 3
    return {"ratio": statistics.median(values), "q25": q[0], "q75": q[2]}


def interleaved(
    plain: Callable[[], Timing],
    variants: dict[str, Callable[[], Timing]],
    rounds: int,
    clock: int,
) -> dict[str, dict[str, float]]:
    """``plain, A, plain, B, ..., plain`` per round (see the module doc). Returns per name the
    median seconds, the median ratio and its 25-75% spread, the other clock's median ratio
    (``ratio_other``) and the ratio of the fastest runs (``best_ratio``)."""
    ratios: dict[str, list[tuple[float, float]]] = {k: [] for k in variants}
    times: dict[str, list[Timing]] = {k: [] for k in variants}
    plain_times: list[Timing] = []
    for _ in range(rounds):
        before = plain()
        plain_times.append(before)
        for name, run in variants.items():
            t = run()
            after = plain()
            plain_times.append(after)
            ratios[name].append((
                t[0] / (0.5 * (before[0] + after[0])),
                t[1] / (0.5 * (before[1] + after[1])),
            ))  # fmt: skip
            times[name].append(t)
            before = after
    other = 1 - clock
    best_plain = min(t[clock] for t in plain_times)
    out = {
        "plain": {
            "median_s": statistics.median(t[clock] for t in plain_times),
            "ratio": 1.0, "q25": 1.0, "q75": 1.0, "ratio_other": 1.0, "best_ratio": 1.0,
        }
    }  # fmt: skip
    for name in variants:
        out[name] = {
            "median_s": statistics.median(t[clock] for t in times[name]),
            **_stats([r[clock] for r in ratios[name]]),
            "ratio_other": statistics.median(r[other] for r in ratios[name]),
            "best_ratio": min(t[clock] for t in times[name]) / best_plain,
        }
    return out


def round_robin(
    runs: dict[str, Callable[[], object]], device: torch.device, rounds: int
) -> dict[str, float]:
    """Median seconds (this thread's CPU time on one CPU thread, else wall clock) of each
    callable, timed round-robin so that drift hits all alike."""
    clock = clock_for(device)
    for run in runs.values():
        run()
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(rounds):
        for name, run in runs.items():
            times[name].append(timed(run, device)[clock])
    return {k: statistics.median(v) for k, v in times.items()}


def machine(device: torch.device) -> str:
    """The CPU model and logical core count (Linux /proc/cpuinfo) or the GPU's name."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    names = [
        line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")
    ]
    if not names:
        return platform.processor() or platform.machine()
    return f"{names[0]}, {len(names)} logical cores"


def load_average() -> str:
    if not hasattr(os, "getloadavg"):
        return "n/a"
    return " / ".join(f"{v:.2f}" for v in os.getloadavg())


def finish(lines: list[str], started: float, markdown: str | None) -> str:
    """The report's text with its closing line (wall time since ``started``, load average),
    printed and, with ``markdown``, written to that file."""
    text = "\n".join(
        [
            *lines,
            f"benchmark wall time {time.perf_counter() - started:.0f} s; load average at the end "
            f"(1 / 5 / 15 min): {load_average()}",
        ]
    )
    print(text, flush=True)
    if markdown:
        Path(markdown).write_text(text + "\n")
    return text


def spread(t: dict[str, float]) -> str:
    return f"{t['q25']:.2f}-{t['q75']:.2f}"
