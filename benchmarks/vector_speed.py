"""Throughput of Gymnasium's async vector env (one worker process per env) next to one env.

    python benchmarks/vector_speed.py                  # both tasks, about two minutes
    python benchmarks/vector_speed.py --task pick_place --rounds 3 --steps 100

For each task and observation (96 x 96 pixels with ``agent_pos``, and state only) it replays a
recorded expert episode's actions in one env in this process, and in
``gym.make_vec(..., vectorization_mode="async")`` with 2 and 4 workers, and counts env steps
per second (all envs together; an episode's end resets it, untimed for the single env,
inside ``step`` for the vector env as Gymnasium does). Rounds interleave the variants (the
machines are shared and noisy); it prints medians over rounds and the median of the
per-round ratios to the single env, and how many CPU cores each variant kept busy (its
processes' CPU time over the wall time): on a shared machine, fewer busy cores than workers
means other work had them, and the ratio says little. Math libraries run one thread per
process, so the workers are what uses the cores.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import drift_envs  # noqa: E402  (first: it picks the headless GL backend before MuJoCo loads)

# isort: split
import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

OBS = {"pixels 96x96": {"obs_type": "pixels_agent_pos"}, "state": {"obs_type": "state"}}


@dataclass
class Args:
    task: str = "all"  # a key of drift_envs.TASKS, or "all"
    rounds: int = 5
    steps: int = 200  # vector steps per round and variant (each moves every env once)
    workers: tuple[int, ...] = (2, 4)


def expert_actions(env_id: str, seed: int = 0) -> np.ndarray:
    """The actions of one expert episode, (T, action_dim)."""
    env = gym.make(env_id, obs_type="state")
    expert = drift_envs.make_expert(env)
    env.reset(seed=seed)
    actions = []
    for _ in range(500):
        actions.append(expert.act())
        _, _, terminated, truncated, _ = env.step(actions[-1])
        if terminated or truncated:
            break
    env.close()
    return np.array(actions)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (Linux /proc)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Single:
    """One env in this process."""

    num_envs = 1

    def __init__(self, env_id: str, kwargs: dict, actions: np.ndarray):
        self.env, self.actions, self.t = gym.make(env_id, **kwargs), actions, 0
        self.env.reset(seed=0)

    def run(self, n: int) -> tuple[float, float]:
        """Env steps per second and the CPU cores the run kept busy."""
        total = 0.0
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(n):
            if self.t == len(self.actions):
                self.env.reset(seed=0)
                self.t = 0
            start = time.perf_counter()
            self.env.step(self.actions[self.t])
            total += time.perf_counter() - start
            self.t += 1
        return n / total, (time.process_time() - cpu) / (time.perf_counter() - wall)

    def close(self) -> None:
        self.env.close()


class Vector:
    """``num_envs`` envs in worker processes; each replays the episode from its own offset."""

    def __init__(self, env_id: str, kwargs: dict, actions: np.ndarray, num_envs: int):
        self.num_envs, self.actions = num_envs, actions
        self.env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="async", **kwargs)
        self.env.reset(seed=0)
        self.offsets = np.arange(num_envs) * (len(actions) // num_envs)
        self.t = 0

    def run(self, n: int) -> tuple[float, float]:
        """Env steps per second (all envs) and the CPU cores the run kept busy (workers and
        this process): fewer than the workers means other work on the machine had them."""
        pids = [process.pid for process in self.env.processes]
        cpu = time.process_time() + sum(cpu_seconds(pid) for pid in pids)
        start = time.perf_counter()
        for _ in range(n):
            self.env.step(self.actions[(self.t + self.offsets) % len(self.actions)])
            self.t += 1
        wall = time.perf_counter() - start
        cpu = time.process_time() + sum(cpu_seconds(pid) for pid in pids) - cpu
        return n * self.num_envs / wall, cpu / wall

    def close(self) -> None:
        self.env.close()


def main(args: Args) -> dict[str, dict[str, float]]:
    tasks = sorted(drift_envs.TASKS) if args.task == "all" else [args.task]
    print(f"{os.cpu_count()} CPU cores; {args.rounds} interleaved rounds of {args.steps} steps")
    # Other work on the machine takes cores from the workers: say how busy it was.
    print("load average (1, 5, 15 min) at start: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    results: dict[str, dict[str, float]] = {}
    for task in tasks:
        env_id = drift_envs.TASKS[task]
        actions = expert_actions(env_id)
        for obs_name, kwargs in OBS.items():
            variants = {"single env": Single(env_id, kwargs, actions)}
            for n in args.workers:
                variants[f"async x{n}"] = Vector(env_id, kwargs, actions, n)
            for variant in variants.values():  # warm-up: first renders, worker start
                variant.run(10)
            rates: dict[str, list[float]] = {name: [] for name in variants}
            cores: dict[str, list[float]] = {name: [] for name in variants}
            for _ in range(args.rounds):
                for name, variant in variants.items():
                    rate, busy = variant.run(args.steps)
                    rates[name].append(rate)
                    cores[name].append(busy)
            print(f"\n{task}, {obs_name}")
            print(f"  {'variant':<12}{'env steps/s':>13}{'vs single':>11}{'cores busy':>12}")
            for name, rate in rates.items():
                ratio = statistics.median(
                    r / s for r, s in zip(rate, rates["single env"], strict=True)
                )
                median, busy = statistics.median(rate), statistics.median(cores[name])
                print(f"  {name:<12}{median:13.0f}{ratio:10.2f}x{busy:12.2f}")
                results[f"{task}/{obs_name}/{name}"] = {
                    "steps_per_s": median,
                    "ratio": ratio,
                    "cores": busy,
                }
            for variant in variants.values():
                variant.close()
    print("\n(medians over rounds; ratio: median of the per-round ratios)")
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    return results


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=["all", *sorted(drift_envs.TASKS)], default=Args.task)
    parser.add_argument("--rounds", type=int, default=Args.rounds)
    parser.add_argument("--steps", type=int, default=Args.steps)
    parser.add_argument("--workers", type=int, nargs="+", default=list(Args.workers))
    ns = parser.parse_args(argv)
    return Args(ns.task, ns.rounds, ns.steps, tuple(ns.workers))


if __name__ == "__main__":
    main(parse_args())
