"""Collect scripted-expert demonstrations into a zarr episode dataset, headless.

    .venv/bin/python examples/collect_demos.py --task pick_place --episodes 100 --out demos.zarr
    .venv/bin/python examples/collect_demos.py --task microwave --episodes 50 --video 3
    .venv/bin/python examples/collect_demos.py --episodes 100 --action-noise 0.005 --obs-type state

Episode k starts from ``reset(seed=seed + k)`` and the expert (``drift_envs.make_expert``)
acts until the episode ends. With ``--action-noise s`` the executed action is the expert's
plus independent Gaussian noise of standard deviation ``s`` per step and dimension (in the
normalised action units, clipped to [-1, 1]) while the *expert's* action is stored as the
label: the demonstrations then visit states off the expert's own path and show it
correcting. Every stored step has ``is_expert_label = True``. The experts tolerate little
noise: they line up within millimetres and a few degrees before they grasp, one action unit
of the gripper's Euler angles is pi rad, and the env's velocity feed-forward turns a jump
between two successive targets into a larger servo step. Measured over 100 stored episodes:
s = 0.005 gives success rates of 0.96 (pick and place) and 0.74 (microwave); at s = 0.01 pick
and place fails every time (docs/environments.md has the table).

Failed episodes: by default they are discarded and collection goes on with the next seed
until ``--episodes`` successful ones are stored (at most ``--max-attempts`` tries); with
``--keep-failed`` every attempt is stored with its ``success`` flag. The dataset's metadata
records which (``failed_episodes``), the noise, and at the end how many attempts it took;
each episode records its seed and attempt number.

Seeds: the DAgger example keeps demonstrations on seeds 0 .. 9999, apart from its online
rollouts (10000 and up) and its validation and test evaluations (100000 and 200000 up; see
``drift_policy.dagger.seeds``). The collection loop is
:func:`drift_envs.data.collect_expert_episodes`, which the DAgger runs' demonstration cache
uses too.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Literal

import tyro

from drift_experiments.settings import Task

ObsType = Literal["pixels_agent_pos", "pixels", "state"]


@dataclasses.dataclass(frozen=True)
class Args:
    """What to collect, how, and where."""

    task: Task = "pick_place"
    """the task (drift_envs.TASKS)"""
    episodes: int = 100
    """episodes to store"""
    out: str = "demos.zarr"
    """path of the zarr dataset to write"""
    seed: int = 0
    """first reset seed: attempt k resets with seed + k (also seeds the action noise)"""
    obs_type: ObsType = "pixels_agent_pos"
    """the env's observations (agent_pos and environment_state are stored in any case)"""
    width: int = 96
    """image width in pixels (pixel observations)"""
    height: int = 96
    """image height in pixels (pixel observations)"""
    action_noise: float = 0.0
    """standard deviation of Gaussian noise added to the executed actions (normalised
    units); the expert's own action is stored as the label"""
    keep_failed: bool = False
    """store failed episodes too (otherwise they are discarded and collection goes on)"""
    max_attempts: int | None = None
    """give up after this many episodes (None: 2 * episodes + 10)"""
    video: int = 0
    """how many of the first attempts to write as mp4 files next to the dataset (a count,
    not a path: OUT_STEM_000.mp4, ...)"""
    overwrite: bool = False
    """replace an existing dataset at --out (without it, an existing dataset is an error and
    nothing is written)"""
    progress: bool = True
    """show a progress bar"""


def main(args: Args) -> dict[str, Any]:
    if args.episodes < 1 or args.action_noise < 0 or args.video < 0:
        raise ValueError(f"need episodes >= 1, action_noise >= 0, video >= 0; got {args}")
    import gymnasium as gym

    import drift_envs
    from drift_envs.data import EpisodeDataset, collect_expert_episodes

    env_id = drift_envs.TASKS[args.task]
    env_kwargs = {"obs_type": args.obs_type, "width": args.width, "height": args.height}
    video_kwargs = {"render_mode": "rgb_array", "render_width": 480, "render_height": 360}
    env = gym.make(env_id, **env_kwargs, **(video_kwargs if args.video else {}))
    out = Path(args.out)
    dataset = EpisodeDataset.create(
        out,
        env_id=env_id,
        env_kwargs=env_kwargs,
        overwrite=args.overwrite,
        metadata={
            "source": "scripted expert (drift_envs.make_expert), examples/collect_demos.py",
            "failed_episodes": "kept" if args.keep_failed else "discarded",
            "action_noise": args.action_noise,
            "labels": "the expert's actions (executed actions had the noise added)",
        },
    )

    def video_path(attempt: int) -> Path | None:
        return out.with_name(f"{out.stem}_{attempt:03d}.mp4") if attempt < args.video else None

    result = collect_expert_episodes(
        env,
        dataset,
        args.episodes,
        first_seed=args.seed,
        keep_failed=args.keep_failed,
        max_attempts=args.max_attempts,
        action_noise=args.action_noise,
        video_path=video_path,
        progress=args.progress,
        desc=args.task,
    )
    env.close()
    summary = {**dataclasses.asdict(result), "success_rate": result.success_rate}
    dataset.update_metadata(collection={**summary, "args": dataclasses.asdict(args)})
    dataset.close()
    print(
        f"{args.task}: success rate {result.success_rate:.2f} ({result.successes}/"
        f"{result.attempts} attempts); stored {result.stored} episodes ({result.stored_steps} "
        f"steps, failed episodes {'kept' if args.keep_failed else 'discarded'}) in {out}"
    )
    if result.stored < args.episodes:
        print(
            f"warning: only {result.stored} of {args.episodes} episodes after "
            f"{result.attempts} attempts"
        )
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args, description=__doc__.split("\n\n")[0]))
