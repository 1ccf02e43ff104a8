"""Evaluation episodes of the learner alone, filmed to mp4: on the MVS tasks the overview and
the arm camera side by side (``drift_envs.video``), on the robosuite tasks the env's own
``render()`` (its front camera)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from drift_experiments import tasks
from drift_experiments.build import make_env

if TYPE_CHECKING:
    import gymnasium as gym

    from drift_experiments.settings import Settings
    from drift_policy.dagger import DaggerRunner

FPS = 25  # every second step of the MVS tasks' 50 Hz control
ROBOSUITE_FPS = 10  # every second step of robosuite's 20 Hz control


class RenderVideo:
    """An mp4 of ``env.render()`` frames (imageio + ffmpeg), one per capture."""

    def __init__(self, path: Path, fps: float) -> None:
        import imageio.v2 as imageio

        path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = imageio.get_writer(path, fps=fps, macro_block_size=2)

    def capture(self, env: gym.Env) -> None:
        self._writer.append_data(env.render())

    def __enter__(self) -> RenderVideo:
        return self

    def __exit__(self, *exc: object) -> None:
        self._writer.close()


def _video(path: Path, task: str) -> Any:
    """The video writer of ``task``'s episodes."""
    if tasks.is_robosuite(task):
        return RenderVideo(path, ROBOSUITE_FPS)
    from drift_envs.video import EpisodeVideo

    return EpisodeVideo(path, fps=FPS)


class EveryOther:
    """Captures every second step into a video."""

    def __init__(self, video: Any) -> None:
        self.video, self.steps = video, 0

    def capture(self, env: gym.Env) -> None:
        if self.steps % 2 == 0:
            self.video.capture(env)
        self.steps += 1


def film_seeds(settings: Settings) -> list[int]:
    """The evaluation seeds in the order they are filmed: all of the evaluation's seeds (at
    least ``videos``), the last evaluation's successful ones first with ``successes-first``."""
    from drift_policy.dagger import read_metrics
    from drift_policy.dagger.seeds import evaluation_seeds

    count, config = settings.output.videos, settings.config
    seeds = list(evaluation_seeds(settings.eval_split, max(count, config.eval_episodes)))
    metrics = settings.run_folder() / "metrics.jsonl"
    if settings.output.video_choice == "successes-first" and metrics.exists():
        evaluations = [r for r in read_metrics(metrics) if "eval_successes" in r]
        if evaluations:
            last = evaluations[-1]
            outcomes = zip(last["eval_seeds"], last["eval_successes"], strict=True)
            won = {seed for seed, success in outcomes if success}
            seeds.sort(key=lambda seed: seed not in won)  # stable: successes first
    return seeds if settings.output.video_choice == "successes-first" else seeds[:count]


def write_videos(runner: DaggerRunner, settings: Settings) -> list[Path]:
    """``settings.output.videos`` learner-only episodes as ``RUN/videos/eval_seedS.mp4``.

    Each episode's sampling noise is seeded by its seed, so a video is the same whenever it
    is filmed (it is not the evaluation's noise: an episode may end otherwise than it did
    there). ``first`` films the first evaluation seeds. ``successes-first`` films seeds in
    :func:`film_seeds`' order until ``videos`` episodes succeeded (or the evaluation's seeds
    run out), keeps those and, if too few succeeded, the first failures; every filmed
    episode's outcome is printed, and which were kept.
    """
    import torch

    from drift_policy.dagger import RolloutConfig, run_rollout

    env = make_env(settings, render_mode="rgb_array", render_width=320, render_height=240)
    config = RolloutConfig(obs_names=runner.obs_names, obs_horizon=runner.policy.obs_horizon)
    wanted, folder = settings.output.videos, runner.run_dir / "videos"
    print(f"writing {wanted} evaluation videos (the learner alone) to {folder}")
    filmed: list[Path] = []  # in the order filmed
    successes: list[Path] = []
    failures: list[Path] = []
    try:
        for seed in film_seeds(settings):
            generator = torch.Generator(device=runner.device).manual_seed(seed)
            path = folder / f"eval_seed{seed}.mp4"
            with _video(path, settings.task) as video:
                episode = run_rollout(
                    env, seed, "learner", config, actor=runner.actor(generator),
                    on_step=EveryOther(video).capture,
                )  # fmt: skip
            filmed.append(path)
            (successes if episode.success else failures).append(path)
            print(f"  {path.name}: {'success' if episode.success else 'failure'}, "
                  f"{len(episode)} steps")  # fmt: skip
            if settings.output.video_choice == "successes-first" and len(successes) == wanted:
                break
    finally:
        env.close()
    if settings.output.video_choice == "first":
        return filmed
    kept = successes + failures[: wanted - len(successes)]
    for path in failures[wanted - len(successes) :]:
        path.unlink()
    print(f"  kept {', '.join(p.name for p in kept)}: {len(successes)} of {len(filmed)} filmed "
          "episodes succeeded")  # fmt: skip
    return kept
