"""The scripted expert on the learners' evaluation seeds: the Expert row of the paper's tables.

Episode k starts from ``reset(seed=...)`` with the k-th seed of the split
(:func:`drift_policy.dagger.seeds.evaluation_seeds`: test ``200_000 + k``, validation
``100_000 + k``), the same seeds the learners are evaluated on, and the task's scripted
expert (``drift_envs.make_expert``; robosuite_drift's for Lift and Can) acts until the episode
ends. Each episode's duration is counted as the learners' evaluation counts it (every step
until the episode ended, a failure at the step cap it ran to), so the figures compare: success
rate, and the task duration (the paper's MSD) over the successful episodes and over all of
them.

The result is a JSON file: the settings, the per-seed outcomes, the figures and their
provenance. If the file already holds the same settings it is read back and nothing runs, so
a sweep computes the Expert row once per task and caches it beside the runs.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

from drift_experiments.provenance import provenance
from drift_experiments.settings import Split, Task


@dataclasses.dataclass(frozen=True)
class ExpertSettings:
    """The expert's evaluation: where, on which seeds, and where its result goes."""

    task: Task = "pick_place"
    """the task (drift_envs.TASKS; lift and can: robosuite_drift.TASKS, in .venv-robosuite)"""
    episodes: int = 30
    """evaluation episodes (the first seeds of the split)"""
    split: Split = "test"
    """evaluation seeds: test (200000 + k, the reported ones) or validation (100000 + k)"""
    max_episode_steps: int | None = None
    """the episode's step cap (None: the task's, 500)"""
    out: str = "expert.json"
    """the JSON file of the result (read back instead of recomputed when it holds the same
    settings)"""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"ExpertSettings.episodes must be >= 1, got {self.episodes}")
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(
                f"ExpertSettings.max_episode_steps must be >= 1, got {self.max_episode_steps}"
            )

    def defining(self) -> dict[str, Any]:
        """What defines the result (``out`` is only where it goes)."""
        return {
            "task": self.task,
            "episodes": self.episodes,
            "split": self.split,
            "max_episode_steps": self.max_episode_steps,
        }


def cached(path: Path, wanted: dict[str, Any]) -> dict[str, Any] | None:
    """The result in ``path`` if it was computed with ``wanted`` settings, else None."""
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    return result if result.get("settings") == wanted else None


def run_episode(env: Any, expert: Any, seed: int) -> tuple[bool, int]:
    """One expert episode from ``reset(seed=seed)``: (success, steps until it ended)."""
    env.reset(seed=seed)
    expert.reset()
    steps, info = 0, {}
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(expert.act())
        steps += 1
    return bool(info.get("is_success", False)), steps


def evaluate_expert(args: ExpertSettings) -> dict[str, Any]:
    """The expert's evaluation (read back from ``args.out`` when it holds the same
    settings), written to ``args.out``."""
    wanted = args.defining()
    out = Path(args.out)
    found = cached(out, wanted)
    if found is not None:
        print(f"the expert's evaluation is cached in {out}: nothing to run")
        return found
    from drift_experiments import tasks
    from drift_policy.dagger.metrics import duration_fields
    from drift_policy.dagger.seeds import evaluation_seeds

    kwargs: dict[str, Any] = {"obs_type": "state"}
    if args.max_episode_steps is not None:
        kwargs["max_episode_steps"] = args.max_episode_steps
    env = tasks.make_env(args.task, **kwargs)
    expert = tasks.make_expert(args.task, env)
    seeds = list(evaluation_seeds(args.split, args.episodes))
    print(f"the expert on {args.task}: {len(seeds)} episodes, {args.split} seeds "
          f"{seeds[0]}-{seeds[-1]}")  # fmt: skip
    start = time.perf_counter()
    successes, durations = [], []
    for seed in seeds:
        success, steps = run_episode(env, expert, seed)
        successes.append(success)
        durations.append(steps)
    env.close()
    result = {
        "settings": wanted,
        "algo": "expert",
        "eval_seeds": seeds,
        "eval_successes": successes,
        "eval_durations": durations,
        "final_success_rate": sum(successes) / len(successes),
        **duration_fields(durations, successes, "final_"),
        "wall_s": time.perf_counter() - start,
        "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "provenance": provenance(),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, out)
    print(
        f"success rate {result['final_success_rate']:.2f}; duration over successes "
        f"{result['final_duration_success_mean']}, over all {result['final_duration_all_mean']}"
        f" steps; written to {out}"
    )
    return result


if __name__ == "__main__":
    import tyro

    evaluate_expert(tyro.cli(ExpertSettings, description=__doc__.split("\n\n")[0]))
