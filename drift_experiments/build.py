"""The pieces of a run built from its settings: the learner, the gate, the loop's
configuration, the online store and the runner that holds them."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drift_experiments import tasks
from drift_experiments.demos import Subset, demos_path, env_kwargs
from drift_experiments.presets import resolve_rank

if TYPE_CHECKING:
    import gymnasium as gym

    from drift_experiments.settings import Settings
    from drift_policy.dagger import DaggerConfig, DaggerRunner, World
    from drift_policy.diffusion import DiffusionPolicy


def resolve_device(settings: Settings) -> Settings:
    """``device="auto"`` made concrete: CUDA when present, else the CPU."""
    if settings.device != "auto":
        return settings
    import torch

    return dataclasses.replace(settings, device="cuda" if torch.cuda.is_available() else "cpu")


def obs_names(settings: Settings) -> dict[str, str]:
    """Policy observation key -> the flat name the env and the datasets use."""
    if settings.obs == "state":
        return {"agent_pos": "agent_pos", "environment_state": "environment_state"}
    camera = tasks.camera(settings.task)
    return {"agent_pos": "agent_pos", camera: f"pixels/{camera}"}


def make_env(settings: Settings, **extra: Any) -> gym.Env:
    return tasks.make_env(settings.task, **env_kwargs(settings), **extra)


def make_policy(settings: Settings, env: gym.Env) -> DiffusionPolicy:
    """The reference diffusion policy sized by the settings. It predicts each chunk relative
    to the measured pose, and the gripper's measured opening is hidden from it (with it, the
    policy learns to copy its own last gripper command)."""
    from drift_policy.diffusion import DiffusionPolicy, PolicyConfig

    config, space = settings.config, env.observation_space
    opening = tasks.opening_index(settings.task)  # the action has agent_pos's layout
    shapes: dict[str, tuple[int, ...]] = {"agent_pos": space["agent_pos"].shape}
    if settings.obs == "state":
        shapes["environment_state"] = space["environment_state"].shape
    else:
        camera = tasks.camera(settings.task)
        h, w, c = space["pixels"][camera].shape
        shapes[camera] = (c, h, w)
    action_dim = env.action_space.shape[0]
    return DiffusionPolicy(
        PolicyConfig(
            action_dim=action_dim,
            obs_shapes=shapes,
            action_reference="agent_pos",
            relative_action_dims=tuple(d for d in range(action_dim) if d != opening),
            hidden_state_dims={"agent_pos": (opening,)},
            down_dims=config.down_dims,
            diffusion_step_embed_dim=config.step_embed_dim,
            image_encoder=config.image_encoder,
            image_widths=config.image_widths,
            image_feature_dim=config.image_feature_dim,
            crop_shape=None if config.crop is None else (config.crop, config.crop),
        )
    )


def r_max_of(settings: Settings) -> int:
    """The largest layer rank of the run's U-Net (built on the meta device: nothing is
    allocated; the image encoder does not change it, so the small one stands in for
    torchvision's when counting)."""
    import torch

    from drift_policy.dagger.adapters import full_rank

    counted = dataclasses.replace(
        settings, config=dataclasses.replace(settings.config, image_encoder="cnn")
    )
    env = make_env(counted)
    try:
        with torch.device("meta"):
            policy = make_policy(counted, env)
    finally:
        env.close()
    return full_rank(policy.noise_net)


def gate_cos(settings: Settings, demos: Subset | None, env: gym.Env | None) -> float | None:
    """The gate's cosine threshold: the configured one, or the paper's rule on the
    demonstrations (None in paper mode without demonstrations)."""
    if settings.config.gate_mode == "thresholds":
        return settings.config.gate_cos
    if demos is None or env is None:
        return None
    from drift_policy.dagger import ActionScale, paper_cos_threshold

    actions = [demos.read(i, "actions") for i in range(len(demos))]
    return paper_cos_threshold(actions, ActionScale(env.action_space))


def dagger_config(settings: Settings, r_max: int, cos_threshold: float) -> DaggerConfig:
    """The loop's configuration (which checks the decay, rank and gate rules)."""
    from drift_policy.dagger import DaggerConfig, ExpertGate

    settings = resolve_device(settings)
    c = settings.config
    return DaggerConfig(
        algo=settings.algo,
        offline_epochs=c.offline_epochs,
        online_iterations=c.online_iterations,
        online_epochs=c.online_epochs,
        batch_size=c.batch_size,
        lr=c.lr,
        lr_warmup_steps=c.lr_warmup_steps,
        r_min=resolve_rank(c.r_min, r_max),
        decay=c.decay,
        tau=c.tau,
        full_rank_margin=c.full_rank_margin,
        rank_policy=c.rank_policy,
        final_share=c.final_share,
        gate=ExpertGate(cos_threshold=cos_threshold, distance_threshold=c.gate_distance),
        takeover_steps=c.takeover_steps,
        gate_reference="agent_pos" if c.gate_on == "motions" else None,
        eval_every=c.eval_every,
        eval_episodes=c.eval_episodes,
        eval_split=settings.eval_split,
        seed=settings.seed,
        device=settings.device,
        fused_adam=settings.device == "cpu",
    )


def online_store(settings: Settings) -> Any:
    """The run's online rollouts: reopened when resuming, new otherwise."""
    from drift_envs.data import EpisodeDataset

    run_dir = settings.run_folder()
    path = run_dir / "online.zarr"
    if (run_dir / "checkpoint.pt").exists() and path.exists():
        return EpisodeDataset.open(path, mode="a")
    return EpisodeDataset.create(
        path,
        env_id=tasks.env_id(settings.task),
        env_kwargs=env_kwargs(settings),
        overwrite=True,
        metadata={"source": f"online rollouts of {settings.algo}, drift_experiments"},
    )


def _env_factory(settings: Settings) -> Callable[[], gym.Env]:
    return lambda: make_env(settings)


def make_runner(
    settings: Settings, world: World, provenance: Mapping[str, Any] | None = None
) -> DaggerRunner:
    """The demonstrations, env, policy, configuration and online store of the run, in a
    runner. Process 0 collects the demonstrations and owns the store; the others read them."""
    import gymnasium as gym
    import torch
    from tqdm import tqdm

    from drift_envs.data import EpisodeDataset
    from drift_experiments.demos import cached_demonstrations
    from drift_policy.dagger import DaggerRunner
    from drift_policy.dagger.adapters import full_rank

    run_dir = settings.run_folder()
    if world.is_main:
        dataset = cached_demonstrations(settings, progress=settings.output.progress)
        online = online_store(settings)
    world.barrier()  # the demonstrations and the store exist from here on
    if not world.is_main:
        dataset = EpisodeDataset.open(demos_path(settings))
        online = EpisodeDataset.open(run_dir / "online.zarr")  # read on resuming only
    demos = Subset(dataset, settings.config.demos)
    torch.manual_seed(settings.seed)
    env = make_env(settings)
    policy = make_policy(settings, env)
    cos = gate_cos(settings, demos, env)
    assert cos is not None
    batch = settings.config.eval_batch
    return DaggerRunner(
        dagger_config(settings, full_rank(policy.noise_net), cos),
        policy,
        env,
        tasks.make_expert(settings.task, env),
        demos,
        online,
        obs_names(settings),
        Path(run_dir),
        make_eval_envs=lambda: gym.vector.SyncVectorEnv([_env_factory(settings)] * batch),
        progress=settings.output.progress,
        log=tqdm.write,
        world=world,
        provenance=provenance,
    )
