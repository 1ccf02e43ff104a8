"""Headless rollout of a task's scripted expert: writes an mp4, prints the success.

    python examples/demo.py                    # pick and place, one episode, seed 0, runs/demo.mp4
    python examples/demo.py --episodes 5 --pretty
    python examples/demo.py --task occluded --out runs/occluded.mp4

The video shows the fixed ``overview`` camera next to the arm camera's ``viewpoint`` image
(the policy's observation, scaled up), each labelled.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np
import tyro

import drift_envs
from drift_envs.video import EpisodeVideo


@dataclass(frozen=True)
class Args:
    """Which episodes to film, and how."""

    task: Literal["pick_place", "microwave", "occluded"] = "pick_place"
    """the task (drift_envs.TASKS)"""
    seed: int = 0
    """reset seed of the first episode (episode k resets with seed + k)"""
    episodes: int = 1
    """how many episodes to film, one after the other, into one video"""
    out: str = "runs/demo.mp4"
    """the mp4 file to write"""
    pretty: bool = False
    """render shadows and multisampling (slower under software rendering)"""
    frame_every: int = 2
    """keep every n-th control step as a frame (50 Hz / 2 = 25 fps)"""

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.frame_every < 1:
            raise ValueError(f"episodes and frame_every must be >= 1, got {self}")


def main(args: Args) -> list[bool]:
    # EpisodeVideo renders the overview camera itself (480 x 360), so no render_mode is needed.
    env = gym.make(
        drift_envs.TASKS[args.task],
        width=120,
        height=90,
        render_quality="pretty" if args.pretty else "fast",
    )
    expert = drift_envs.make_expert(env)
    out = Path(args.out)
    successes = []
    print(f"filming the expert on {env.spec.id}")
    with EpisodeVideo(out, fps=50 / args.frame_every) as video:
        for episode in range(args.episodes):
            env.reset(seed=args.seed + episode)
            expert.reset()
            step, done, info = 0, False, {"is_success": False}
            while not done:
                if step % args.frame_every == 0:
                    video.capture(env)
                _, _, terminated, truncated, info = env.step(expert.act())
                done = terminated or truncated
                step += 1
            video.capture(env)
            successes.append(bool(info["is_success"]))
            seed = args.seed + episode
            print(f"episode {episode} (seed {seed}): success={successes[-1]}, {step} steps")
    env.close()
    print(f"success rate {np.mean(successes):.2f} over {len(successes)} episode(s); video: {out}")
    return successes


if __name__ == "__main__":
    main(tyro.cli(Args, description=__doc__.splitlines()[0]))
