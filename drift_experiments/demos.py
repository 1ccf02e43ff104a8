"""The demonstration cache: one dataset per task, observations, count and environment
version, collected once and shared by every run that asks for it.

The MVS tasks' demonstrations are recorded by ``drift_envs.data.collect_expert_episodes``
(which also stores the state vectors beside pixel observations); the robosuite tasks' by the
DAgger loop's own expert rollouts (:func:`drift_policy.dagger.run_rollout`), which store what
the env observes."""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drift_experiments import tasks

if TYPE_CHECKING:
    import gymnasium as gym

    from drift_envs.data import Collection, EpisodeDataset
    from drift_experiments.settings import Settings


def env_kwargs(settings: Settings) -> dict[str, Any]:
    """The ``gym.make`` keywords of the run's task (observations, image size, length)."""
    config = settings.config
    kwargs: dict[str, Any] = {"obs_type": config.obs}
    if config.obs != "state":
        kwargs.update(width=config.image_size, height=config.image_size)
    if config.max_episode_steps is not None:
        kwargs["max_episode_steps"] = config.max_episode_steps
    if config.camera != "active":  # the default is left out: older datasets record no camera
        kwargs["camera"] = config.camera
    return kwargs


def demos_path(settings: Settings) -> Path:
    """Where the run's demonstrations are: ``--demos-path``, or the cache
    ``OUT/demos/TASK-OBS[-SIZEpx]-COUNT[-maxSTEPS][-cameraMODE]-envsVERSION.zarr`` (a new version of
    drift_envs may move the robot's start or the expert, so its demonstrations are new; the
    robosuite tasks end in ``-robosuiteVERSION``, robosuite_drift's version)."""
    if settings.demos_path is not None:
        return Path(settings.demos_path)
    config = settings.config
    size = f"-{config.image_size}px" if config.obs != "state" else ""
    steps = f"-max{config.max_episode_steps}" if config.max_episode_steps else ""
    camera = "" if config.camera == "active" else f"-camera{config.camera}"
    name = f"{settings.task}-{config.obs}{size}-{config.demos}{steps}{camera}"
    name += f"-{tasks.env_version(settings.task)}"
    return Path(settings.output.out) / "demos" / f"{name}.zarr"


def cached_demonstrations(settings: Settings, progress: bool = True) -> EpisodeDataset:
    """The run's demonstrations: at least ``config.demos`` expert episodes (seeds 0, 1, ...),
    collected on first use (failed ones too when ``successful_demos_only`` is off) and reused
    after. Written aside and renamed, so runs started side by side never see half a dataset."""
    from drift_envs.data import EpisodeDataset, collect_expert_episodes

    path, config = demos_path(settings), settings.config
    if path.exists():
        dataset = EpisodeDataset.open(path)
        if len(dataset) < config.demos:
            raise ValueError(f"{path} holds {len(dataset)} episodes, fewer than {config.demos}")
        print(f"demonstrations: {config.demos} of the {len(dataset)} episodes cached in {path}")
        return dataset
    if settings.demos_path is not None:
        raise FileNotFoundError(f"demos_path {str(path)!r} does not exist")
    env_id, kwargs = tasks.env_id(settings.task), env_kwargs(settings)
    keep_failed = not config.successful_demos_only
    staging = path.with_name(f".{path.name}.{os.getpid()}.collecting")
    env = tasks.make_env(settings.task, **kwargs)
    dataset = EpisodeDataset.create(
        staging,
        env_id=env_id,
        env_kwargs=kwargs,
        overwrite=True,
        metadata={
            "source": "scripted expert, drift_experiments demonstration cache",
            "failed_episodes": "kept" if keep_failed else "discarded",
        },
    )
    if tasks.is_robosuite(settings.task):
        expert = tasks.make_expert(settings.task, env)
        result = collect_rollouts(
            env, expert, dataset, config.demos, keep_failed, config.demo_attempts(), progress
        )
    else:
        result = collect_expert_episodes(
            env, dataset, config.demos, 0, keep_failed, config.demo_attempts(), progress=progress
        )
    dataset.update_metadata(collection={**dataclasses.asdict(result), "first_seed": 0})
    dataset.close()
    env.close()
    if result.stored < config.demos:
        shutil.rmtree(staging, ignore_errors=True)
        raise RuntimeError(f"the expert succeeded only {result.stored} times in {result.attempts}")
    try:
        os.rename(staging, path)
        print(f"demonstrations: {config.demos} episodes collected into {path}")
    except OSError:  # another run finished the same collection first
        shutil.rmtree(staging, ignore_errors=True)
    return EpisodeDataset.open(path)


def collect_rollouts(
    env: gym.Env,
    expert: Any,
    dataset: EpisodeDataset,
    episodes: int,
    keep_failed: bool,
    max_attempts: int,
    progress: bool = True,
) -> Collection:
    """The expert's episodes from ``reset(seed=k)``, k = 0, 1, ..., into ``dataset`` as the
    DAgger loop records its expert rollouts (every step an expert label), until it holds
    ``episodes`` (failed ones only with ``keep_failed``) or ``max_attempts`` were made."""
    from tqdm import tqdm

    from drift_envs.data import Collection
    from drift_policy.dagger import RolloutConfig, run_rollout

    config = RolloutConfig(obs_names={}, obs_horizon=1)
    attempts = successes = stored = steps = 0
    with tqdm(total=episodes, desc="demonstrations", unit="episode", disable=not progress) as bar:
        while stored < episodes and attempts < max_attempts:
            episode = run_rollout(env, attempts, "expert", config, expert=expert)
            attempts += 1
            successes += episode.success
            if episode.success or keep_failed:
                dataset.append(episode)
                stored += 1
                steps += len(episode)
                bar.update(1)
    return Collection(attempts, successes, stored, steps)


class Subset:
    """The first ``count`` episodes of a dataset, as the loop's episode source."""

    def __init__(self, dataset: EpisodeDataset, count: int) -> None:
        if not 1 <= count <= len(dataset):
            raise ValueError(f"count must be in [1, {len(dataset)}], got {count}")
        self.dataset, self.indices = dataset, list(range(count))

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def lengths(self) -> Any:
        return self.dataset.lengths[self.indices]

    def read(self, episode: int, name: str, start: int = 0, stop: int | None = None) -> Any:
        return self.dataset.read(self.indices[episode], name, start, stop)
