"""The scripted expert on the learners' evaluation seeds: the Expert row of the paper's tables.

    .venv/bin/python examples/expert_eval.py --task pick_place --episodes 30
    .venv/bin/python examples/expert_eval.py --task microwave --split validation --out mw.json

Episode k starts from ``reset(seed=...)`` with the k-th seed of the split
(:func:`drift_policy.dagger.seeds.evaluation_seeds`: test ``200_000 + k``, validation
``100_000 + k``), the same seeds the learners of ``examples/dagger.py`` are evaluated on, and
the expert (``drift_envs.make_expert``) acts until the episode ends. Each episode's duration
is counted as the learners' evaluation counts it (every step until the episode ended, a
failure at the step cap it ran to), so the figures compare: success rate, and the task
duration (the paper's MSD) over the successful episodes and over all of them, each the mean
and sample standard deviation over episodes.

The result is a JSON file (``--out``): the settings, the per-seed outcomes and the figures.
If the file already holds the same settings it is read back and nothing runs, so
``examples/reproduce.py`` computes the Expert row once per task and caches it beside the runs.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any, Literal

import cli
import collect_demos

Task = collect_demos.Task
Split = Literal["validation", "test"]


@dataclasses.dataclass
class Args:
    task: Task = "pick_place"
    """the task (drift_envs.TASKS)"""
    episodes: int = 30
    """evaluation episodes (the first seeds of the split)"""
    split: Split = "test"
    """evaluation seeds: test (200000 + k, the reported ones) or validation (100000 + k)"""
    max_episode_steps: int | None = None
    """the episode's step cap (none: the task's 500)"""
    out: str = "expert.json"
    """the JSON file of the result (read back instead of recomputed when it holds the same
    settings)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return cli.parse(Args, argv, __doc__.split("\n\n")[0])


def settings(args: Args) -> dict[str, Any]:
    """What defines the result (``out`` is only where it goes)."""
    return {
        "task": args.task,
        "episodes": args.episodes,
        "split": args.split,
        "max_episode_steps": args.max_episode_steps,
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


def main(args: Args) -> dict[str, Any]:
    wanted = settings(args)
    out = Path(args.out)
    found = cached(out, wanted)
    if found is not None:
        print(f"the expert's evaluation is cached in {out}: nothing to run")
        return found
    import gymnasium as gym

    import drift_envs
    from drift_policy.dagger.metrics import duration_fields
    from drift_policy.dagger.seeds import evaluation_seeds

    kwargs: dict[str, Any] = {"obs_type": "state"}
    if args.max_episode_steps is not None:
        kwargs["max_episode_steps"] = args.max_episode_steps
    env = gym.make(drift_envs.TASKS[args.task], **kwargs)
    expert = drift_envs.make_expert(env)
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
    main(parse_args())
