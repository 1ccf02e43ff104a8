"""Collect scripted-expert demonstrations into a zarr episode dataset, headless.

    python examples/collect_demos.py --task pick_place --episodes 100 --out demos.zarr
    python examples/collect_demos.py --task microwave --episodes 50 --out mw.zarr --video 3
    python examples/collect_demos.py --episodes 100 --action-noise 0.005 --obs-type state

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
and place fails every time (README.md has the table).

Failed episodes: by default they are discarded and collection goes on with the next seed
until ``--episodes`` successful ones are stored (at most ``--max-attempts`` tries); with
``--keep-failed`` every attempt is stored with its ``success`` flag. The dataset's metadata
records which (``failed_episodes``), the noise, and at the end how many attempts it took;
each episode records its seed and attempt number.

``--video N`` writes the first N attempts as mp4s (overview and arm camera side by side)
next to the dataset.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import drift_envs
from drift_envs.data import EpisodeDataset, EpisodeRecorder
from drift_envs.video import EpisodeVideo

OBS_TYPES = ("pixels_agent_pos", "pixels", "state")


@dataclass
class Args:
    task: str = "pick_place"  # one of drift_envs.TASKS
    episodes: int = 100  # episodes to store
    out: str = "demos.zarr"
    seed: int = 0  # episode k is reset with seed + k
    obs_type: str = "pixels_agent_pos"  # agent_pos and environment_state are always stored
    width: int = 96
    height: int = 96
    action_noise: float = 0.0  # std of Gaussian noise on the executed actions
    keep_failed: bool = False  # store failed episodes too (default: discard and go on)
    max_attempts: int = 0  # give up after this many episodes (0: 2 * episodes + 10)
    video: int = 0  # write the first N attempts as mp4
    overwrite: bool = False
    progress: bool = True


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    defaults = Args()
    parser.add_argument("--task", choices=sorted(drift_envs.TASKS), default=defaults.task)
    parser.add_argument("--episodes", type=int, default=defaults.episodes)
    parser.add_argument("--out", default=defaults.out)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--obs-type", choices=OBS_TYPES, default=defaults.obs_type)
    parser.add_argument("--width", type=int, default=defaults.width)
    parser.add_argument("--height", type=int, default=defaults.height)
    parser.add_argument("--action-noise", type=float, default=defaults.action_noise)
    parser.add_argument("--keep-failed", action="store_true")
    parser.add_argument("--max-attempts", type=int, default=defaults.max_attempts)
    parser.add_argument("--video", type=int, default=defaults.video)
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--no-progress", dest="progress", action="store_false")
    return Args(**vars(parser.parse_args(argv)))


def main(args: Args) -> dict:
    if args.episodes < 1 or args.action_noise < 0 or args.video < 0:
        raise ValueError(f"need episodes >= 1, action_noise >= 0, video >= 0; got {args}")
    env_id = drift_envs.TASKS[args.task]
    env_kwargs = {"obs_type": args.obs_type, "width": args.width, "height": args.height}
    video_kwargs = {"render_mode": "rgb_array", "render_width": 480, "render_height": 360}
    env = gym.make(env_id, **env_kwargs, **(video_kwargs if args.video else {}))
    expert = drift_envs.make_expert(env)
    recorder = EpisodeRecorder(env)
    noise = np.random.default_rng(args.seed)
    max_attempts = args.max_attempts or 2 * args.episodes + 10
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

    attempts, successes = 0, 0
    bar = tqdm(total=args.episodes, unit="episode", disable=not args.progress)
    while len(dataset) < args.episodes and attempts < max_attempts:
        seed = args.seed + attempts
        recorder.reset(seed=seed)
        expert.reset()
        video = (
            EpisodeVideo(out.with_name(f"{out.stem}_{attempts:03d}.mp4"))
            if attempts < args.video
            else None
        )
        while not recorder.done:
            if video is not None and len(recorder) % 2 == 0:
                video.capture(env)
            label = expert.act()
            action = label
            if args.action_noise:
                action = label + noise.normal(0.0, args.action_noise, label.shape)
                action = np.clip(action, -1.0, 1.0).astype(np.float32)
            recorder.step(action, label=label, is_expert_label=True)
        episode = recorder.episode(attrs={"seed": seed, "attempt": attempts})
        if video is not None:
            video.capture(env)
            video.close()
        attempts += 1
        successes += episode.success
        if episode.success or args.keep_failed:
            dataset.append(episode)
            bar.update(1)
        bar.set_postfix(success_rate=f"{successes / attempts:.2f}", attempts=attempts)
    bar.close()
    env.close()

    summary = {
        "attempts": attempts,
        "successes": successes,
        "success_rate": successes / attempts,
        "stored": len(dataset),
        "stored_steps": int(dataset.lengths.sum()),
    }
    dataset.update_metadata(collection={**summary, "args": asdict(args)})
    dataset.close()
    print(
        f"{args.task}: success rate {summary['success_rate']:.2f} ({successes}/{attempts} "
        f"attempts); stored {summary['stored']} episodes ({summary['stored_steps']} steps, "
        f"failed episodes {'kept' if args.keep_failed else 'discarded'}) in {out}"
    )
    if len(dataset) < args.episodes:
        print(f"warning: only {len(dataset)} of {args.episodes} episodes after {attempts} attempts")
    return summary


if __name__ == "__main__":
    main(parse_args())
