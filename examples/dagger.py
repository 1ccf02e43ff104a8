"""DRIFT-DAgger and its baselines on an MVS task, headless, resumable.

    python examples/dagger.py --algo drift-dagger --task pick_place --obs state --preset cpu
    python examples/dagger.py --algo hg-dagger --preset cpu --seed 1
    python examples/dagger.py --algo bc --preset smoke --out /tmp/runs

What it does, top to bottom:

1. Demonstrations: the scripted expert's successful episodes (``reset(seed=k)`` for
   k = 0, 1, ...), collected once into ``OUT/demos/`` and reused by every run that asks for
   the same task and count (or ``--demos PATH`` for an existing dataset).
2. The learner: the reference diffusion policy (:mod:`drift_policy.diffusion`) sized by the
   preset, predicting each chunk relative to the measured pose, with the gripper's measured
   opening hidden from it (it copies its own last gripper command otherwise).
3. The loop (:class:`drift_policy.dagger.DaggerRunner`): offline bootstrapping, then online
   iterations (one rollout each, then training on everything), metrics in
   ``RUN/metrics.jsonl``, a checkpoint after every epoch and iteration. Run the same command
   again after a crash or a kill and it continues from the last complete step.
4. At the end: ``RUN/summary.json``, eval videos ``RUN/videos/*.mp4``, the plots of
   ``examples/plot_results.py`` and the metrics table on stdout.

Presets: ``smoke`` (seconds; the tests run it), ``demo`` (a few minutes: what ``make demo``
runs), ``cpu`` (a real run for a 2-core machine: state observations, a (32, 64, 128) U-Net
whose largest layer rank is 128, r_min = 16) and ``paper`` (the paper's settings, for a GPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import drift_envs
from drift_envs.data import EpisodeDataset, EpisodeRecorder
from drift_envs.video import EpisodeVideo
from drift_policy.dagger import ALGORITHMS, DaggerConfig, DaggerRunner, ExpertGate, run_rollout
from drift_policy.dagger.rollout import RolloutConfig
from drift_policy.diffusion import DiffusionPolicy, PolicyConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
import plot_results

OBS_TYPES = ("state", "pixels_agent_pos")
GRIPPER_OPENING = 9  # index of the measured opening in agent_pos (drift_envs.spaces)


@dataclasses.dataclass(frozen=True)
class Preset:
    """Data, network and loop sizes of one preset."""

    demos: int
    policy: dict[str, Any]
    dagger: dict[str, Any]
    eval_batch: int = 10  # evaluation episodes stepped together (one batched policy call)
    max_episode_steps: int | None = None  # None: the task's 500
    successful_demos_only: bool = True  # False for episodes cut too short to succeed


# The gate (README: "DRIFT-DAgger", with the measurements behind it): the expert takes over
# when the cosine similarity of the two normalised actions drops below 0.9, which with the MVS
# absolute targets means a disagreement on the gripper, or when the two targets are more than
# 0.3 apart (Euclidean, normalised units: several centimetres, or the gripper half-way off).
GATE = ExpertGate(cos_threshold=0.9, distance_threshold=0.3)

PRESETS: dict[str, Preset] = {
    "smoke": Preset(
        demos=2,
        policy={"down_dims": (16, 32, 64), "diffusion_step_embed_dim": 16},
        dagger={
            "offline_epochs": 2,
            "online_iterations": 2,
            "batch_size": 16,
            "lr": 1e-3,
            "r_min": 8,
            "eval_every": 1,
            "eval_episodes": 2,
        },
        eval_batch=2,
        max_episode_steps=48,
        successful_demos_only=False,
    ),
    "cpu": Preset(
        demos=20,
        policy={"down_dims": (32, 64, 128), "diffusion_step_embed_dim": 128},
        dagger={
            "offline_epochs": 50,
            "online_iterations": 30,
            "online_epochs": 2.0,
            "batch_size": 64,
            "lr": 1e-3,
            "r_min": 16,
            "full_rank_margin": 2,
            "takeover_steps": 32,
            "eval_every": 10,
            "eval_episodes": 30,
        },
    ),
    "paper": Preset(
        demos=100,
        policy={"down_dims": (256, 512, 1024), "diffusion_step_embed_dim": 256},
        dagger={
            "offline_epochs": 100,
            "online_iterations": 100,
            "batch_size": 256,
            "lr": 1e-4,
            "r_min": 256,
            "full_rank_margin": 32,
            "eval_every": 10,
            "eval_episodes": 50,
        },
    ),
}

# make demo: the cpu preset's bootstrapping, then five online iterations and one evaluation.
PRESETS["demo"] = dataclasses.replace(
    PRESETS["cpu"],
    dagger={**PRESETS["cpu"].dagger, "online_iterations": 5, "eval_every": 0, "eval_episodes": 10},
)


@dataclasses.dataclass
class Args:
    algo: str = "drift-dagger"  # one of drift_policy.dagger.ALGORITHMS
    task: str = "pick_place"  # one of drift_envs.TASKS
    obs: str = "state"  # "state" or "pixels_agent_pos"
    preset: str = "cpu"
    seed: int = 0  # training randomness and online rollout seeds; evaluation seeds are fixed
    out: str = "runs"
    run_dir: str = ""  # default OUT/TASK-OBS-PRESET/ALGO-sSEED
    demos: str = ""  # an existing demonstration dataset (default: collected into OUT/demos)
    device: str = "auto"  # "auto": CUDA when present, else CPU
    threads: int = 0  # torch CPU threads (0: torch's default)
    videos: int = 2  # learner-only evaluation episodes written as mp4 at the end
    offline_epochs: int = 0  # > 0: override the preset's
    online_iterations: int = -1  # >= 0: override the preset's
    eval_episodes: int = 0  # > 0: override the preset's
    plots: bool = True
    progress: bool = True


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    defaults = Args()
    parser.add_argument("--algo", choices=sorted(ALGORITHMS), default=defaults.algo)
    parser.add_argument("--task", choices=sorted(drift_envs.TASKS), default=defaults.task)
    parser.add_argument("--obs", choices=OBS_TYPES, default=defaults.obs)
    parser.add_argument("--preset", choices=sorted(PRESETS), default=defaults.preset)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--out", default=defaults.out)
    parser.add_argument("--run-dir", default=defaults.run_dir)
    parser.add_argument("--demos", default=defaults.demos)
    parser.add_argument("--device", default=defaults.device)
    parser.add_argument("--threads", type=int, default=defaults.threads)
    parser.add_argument("--videos", type=int, default=defaults.videos)
    parser.add_argument("--offline-epochs", type=int, default=defaults.offline_epochs)
    parser.add_argument("--online-iterations", type=int, default=defaults.online_iterations)
    parser.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes)
    parser.add_argument("--no-plots", dest="plots", action="store_false")
    parser.add_argument("--no-progress", dest="progress", action="store_false")
    return Args(**vars(parser.parse_args(argv)))


def env_kwargs(args: Args, preset: Preset) -> dict[str, Any]:
    kwargs: dict[str, Any] = {"obs_type": args.obs}
    if preset.max_episode_steps is not None:
        kwargs["max_episode_steps"] = preset.max_episode_steps
    return kwargs


def obs_names(args: Args) -> dict[str, str]:
    """Policy observation key -> the flat name the env and the datasets use."""
    if args.obs == "state":
        return {"agent_pos": "agent_pos", "environment_state": "environment_state"}
    return {"agent_pos": "agent_pos", "viewpoint": "pixels/viewpoint"}


def collect_demos(
    path: Path,
    env_id: str,
    kwargs: dict[str, Any],
    count: int,
    successful_only: bool,
    progress: bool,
) -> EpisodeDataset:
    """The expert's first ``count`` successful episodes (seeds 0, 1, ...) at ``path``
    (any ``count`` episodes unless ``successful_only``).

    Written aside and renamed, so runs started side by side never see half a dataset.
    """
    if path.exists():
        dataset = EpisodeDataset.open(path)
        if len(dataset) >= count:
            return dataset
        raise ValueError(f"{path} holds {len(dataset)} episodes, fewer than {count}")
    staging = path.with_name(f".{path.name}.{os.getpid()}.collecting")
    env = gym.make(env_id, **kwargs)
    expert, recorder = drift_envs.make_expert(env), EpisodeRecorder(env)
    dataset = EpisodeDataset.create(
        staging,
        env_id=env_id,
        env_kwargs=kwargs,
        overwrite=True,
        metadata={
            "source": "scripted expert, examples/dagger.py",
            "failed_episodes": "skipped" if successful_only else "kept",
        },
    )
    seed = 0
    with tqdm(total=count, desc="demonstrations", unit="episode", disable=not progress) as bar:
        while len(dataset) < count:
            if seed >= 3 * count + 10:
                raise RuntimeError(f"the expert succeeded only {len(dataset)} times in {seed}")
            recorder.reset(seed=seed)
            expert.reset()
            while not recorder.done:
                recorder.step(expert.act())
            episode = recorder.episode(attrs={"seed": seed})
            if episode.success or not successful_only:
                dataset.append(episode)
                bar.update(1)
            seed += 1
    dataset.close()
    env.close()
    try:
        os.rename(staging, path)
    except OSError:  # another run finished the same collection first
        import shutil

        shutil.rmtree(staging, ignore_errors=True)
    return EpisodeDataset.open(path)


def make_policy(args: Args, preset: Preset, env: gym.Env) -> DiffusionPolicy:
    space = env.observation_space
    shapes: dict[str, tuple[int, ...]] = {"agent_pos": space["agent_pos"].shape}
    if args.obs == "state":
        shapes["environment_state"] = space["environment_state"].shape
    else:
        h, w, c = space["pixels"]["viewpoint"].shape
        shapes["viewpoint"] = (c, h, w)
    action_dim = env.action_space.shape[0]
    config = PolicyConfig(
        action_dim=action_dim,
        obs_shapes=shapes,
        action_reference="agent_pos",
        relative_action_dims=tuple(d for d in range(action_dim) if d != GRIPPER_OPENING),
        hidden_state_dims={"agent_pos": (GRIPPER_OPENING,)},
        **preset.policy,
    )
    return DiffusionPolicy(config)


def write_videos(runner: DaggerRunner, args: Args, env_id: str, kwargs: dict[str, Any]) -> list:
    """``args.videos`` learner-only episodes on the first evaluation seeds, as mp4."""
    if args.videos <= 0:
        return []
    env = gym.make(env_id, **kwargs, render_mode="rgb_array", render_width=320, render_height=240)
    config = RolloutConfig(obs_names=runner.obs_names, obs_horizon=runner.policy.obs_horizon)
    generator = torch.Generator(device=runner.device).manual_seed(runner.config.eval_seed)
    results = []
    for k in range(args.videos):
        seed = runner.config.eval_seed + k
        path = runner.run_dir / "videos" / f"eval_seed{seed}.mp4"
        with EpisodeVideo(path, fps=25) as video:
            episode = run_rollout(
                env,
                seed,
                "learner",
                config,
                actor=runner.actor(generator),
                on_step=EveryOther(video).capture,
            )
        results.append({"path": str(path), "seed": seed, "success": episode.success})
    env.close()
    return results


class EveryOther:
    """Captures every second step into a video (25 fps from 50 Hz control)."""

    def __init__(self, video: EpisodeVideo) -> None:
        self.video, self.steps = video, 0

    def capture(self, env: gym.Env) -> None:
        if self.steps % 2 == 0:
            self.video.capture(env)
        self.steps += 1


def print_table(summary: dict[str, Any]) -> None:
    def fmt(value: Any, spec: str = ".3f") -> str:
        return "-" if value is None else format(value, spec)

    rows = [
        ("algorithm", summary["algo"]),
        ("success rate", fmt(summary["final_success_rate"], ".2f")),
        ("episodes evaluated", fmt(summary["final_eval_episodes"], "d")),
        (
            "duration mean / std (steps)",
            f"{fmt(summary['final_duration_mean'], '.1f')} / "
            f"{fmt(summary['final_duration_std'], '.1f')}",
        ),
        ("expert labels offline", fmt(summary["labels_offline"], "d")),
        ("expert labels online", fmt(summary["labels_online"], "d")),
        ("interventions", fmt(summary["interventions"], "d")),
        ("cumulative training time (s)", fmt(summary["ct_s"], ".1f")),
        ("mean batch time offline (ms)", fmt(_ms(summary["mbt_offline_s"]), ".1f")),
        ("mean batch time online (ms)", fmt(_ms(summary["mbt_online_s"]), ".1f")),
        ("mean batch time overall (ms)", fmt(_ms(summary["mbt_all_s"]), ".1f")),
        ("final trainable rank", fmt(summary["final_rank"], "d")),
        ("final trainable parameters", fmt(summary["final_trainable"], "d")),
    ]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else 1e3 * seconds


def main(args: Args) -> dict[str, Any]:
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    preset = PRESETS[args.preset]
    env_id = drift_envs.TASKS[args.task]
    kwargs = env_kwargs(args, preset)
    out = Path(args.out)
    run_dir = Path(args.run_dir or out / f"{args.task}-{args.obs}-{args.preset}" / run_name(args))
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"

    demos_path = Path(args.demos) if args.demos else out / "demos" / demo_name(args, preset)
    demos = collect_demos(
        demos_path, env_id, kwargs, preset.demos, preset.successful_demos_only, args.progress
    )
    demo_indices = list(range(preset.demos))

    torch.manual_seed(args.seed)
    env = gym.make(env_id, **kwargs)
    policy = make_policy(args, preset, env)
    loop = dict(preset.dagger)
    if args.offline_epochs > 0:
        loop["offline_epochs"] = args.offline_epochs
    if args.online_iterations >= 0:
        loop["online_iterations"] = args.online_iterations
    if args.eval_episodes > 0:
        loop["eval_episodes"] = args.eval_episodes
    config = DaggerConfig(
        algo=args.algo,
        gate=GATE,
        rollout_seed=10_000 + 1_000 * args.seed,
        seed=args.seed,
        device=device,
        fused_adam=device == "cpu",
        progress=args.progress,
        **loop,
    )
    online_path = run_dir / "online.zarr"
    if (run_dir / "checkpoint.pt").exists() and online_path.exists():
        online = EpisodeDataset.open(online_path, mode="a")
    else:
        online = EpisodeDataset.create(
            online_path,
            env_id=env_id,
            env_kwargs=kwargs,
            overwrite=True,
            metadata={"source": f"online rollouts of {args.algo}, examples/dagger.py"},
        )

    def make_eval_envs() -> gym.vector.VectorEnv:
        return gym.vector.SyncVectorEnv(
            [_env_factory(env_id, kwargs) for _ in range(preset.eval_batch)]
        )

    runner = DaggerRunner(
        config,
        policy,
        env,
        drift_envs.make_expert(env),
        Subset(demos, demo_indices),
        online,
        obs_names(args),
        run_dir,
        make_eval_envs=make_eval_envs,
    )
    (run_dir / "args.json").write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")
    summary = runner.run()
    summary["videos"] = write_videos(runner, args, env_id, kwargs)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    online.close()
    env.close()
    if args.plots:
        plot_results.main(plot_results.Args(run_dirs=[str(run_dir)], out=str(run_dir / "plots")))
    print(f"\n{args.algo} on {args.task} ({args.obs}, preset {args.preset}), run folder {run_dir}")
    print_table(summary)
    return summary


def run_name(args: Args) -> str:
    return f"{args.algo}-s{args.seed}"


def demo_name(args: Args, preset: Preset) -> str:
    steps = f"-max{preset.max_episode_steps}" if preset.max_episode_steps else ""
    return f"{args.task}-{args.obs}-{preset.demos}{steps}.zarr"


def _env_factory(env_id: str, kwargs: dict[str, Any]) -> Callable[[], gym.Env]:
    return lambda: gym.make(env_id, **kwargs)


class Subset:
    """The first episodes of a dataset, as the loop's episode source."""

    def __init__(self, dataset: EpisodeDataset, indices: list[int]) -> None:
        self.dataset, self.indices = dataset, indices

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def lengths(self) -> np.ndarray:
        return self.dataset.lengths[self.indices]

    def read(self, episode: int, name: str, start: int = 0, stop: int | None = None):
        return self.dataset.read(self.indices[episode], name, start, stop)


if __name__ == "__main__":
    main(parse_args())
