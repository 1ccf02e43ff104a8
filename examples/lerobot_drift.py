"""Train LeRobot's DiffusionPolicy with DRIFT rank modulation, inside LeRobot's own step.

LeRobot's dataset, processors, policy, loss (``policy.forward``), optimizer and learning-rate
presets, as ``lerobot-train`` uses them; DRIFT adds three lines: modulate the U-Net, build a
rank scheduler over the optimizer, step it at the end of every epoch. The result is saved the
LeRobot way (``save_pretrained`` of the policy and its processors), so ``lerobot-eval`` and
``DiffusionPolicy.from_pretrained`` load it with no knowledge of drift_policy.

Needs Python 3.12 and ``lerobot[diffusion,dataset]`` 0.6 (``make venv-lerobot``)::

    python examples/export_lerobot.py runs/demos/pick_place-state-20.zarr data/pick_place
    python examples/lerobot_drift.py --dataset-root data/pick_place --epochs 20 \
        --out runs/lerobot-drift
    MUJOCO_GL=egl lerobot-eval --policy.path=runs/lerobot-drift --env.type=drift_mvs \
        --env.obs_type=state --eval.n_episodes=10 --eval.batch_size=2 --policy.device=cpu
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Literal

import torch
import tyro
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_policy, make_pre_post_processors
from torch import nn

import drift_policy as dp


@dataclasses.dataclass(frozen=True)
class Settings:
    """What to train on, the policy's size, and DRIFT's schedule."""

    dataset_root: str
    """a LeRobotDataset folder (examples/export_lerobot.py writes one from our data)"""
    repo_id: str = "local/drift_mvs"
    """the dataset's name as it was written"""
    out: str = "runs/lerobot-drift"
    """where the trained policy and its processors are saved"""
    epochs: int = 20
    """passes over the dataset; the rank changes between epochs"""
    batch_size: int = 32
    down_dims: tuple[int, ...] = (128, 256, 512)
    """the U-Net's widths (LeRobot's default is (512, 1024, 2048))"""
    horizon: int = 64
    """LeRobot's default; n_action_steps = horizon / 2"""
    decay: Literal["linear", "cosine", "sigmoid", "exponential"] = "sigmoid"
    """the rank decay over decay_epochs (drift_policy.RankSchedule)"""
    tau: float = 0.5
    """the sigmoid's and the exponential's rate (the paper's 0.5)"""
    decay_epochs: int | None = None
    """epochs the rank takes to reach r_min (none: every epoch)"""
    r_min: float = 1 / 8
    """the final rank as a fraction of the largest layer's full rank"""
    rank_policy: Literal["uniform", "relative"] = "uniform"
    """how a scheduled rank becomes the layers' ranks"""
    seed: int = 0
    device: str = "cpu"
    num_workers: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "horizon"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if self.horizon % 2:
            raise ValueError(f"--horizon must be even (the U-Net halves it), got {self.horizon}")
        if not 0 < self.r_min <= 1:
            raise ValueError(f"--r-min must be a fraction in (0, 1], got {self.r_min}")
        if self.decay_epochs is not None and not 1 <= self.decay_epochs <= self.epochs:
            raise ValueError(
                f"--decay-epochs must be between 1 and --epochs ({self.epochs}), "
                f"got {self.decay_epochs}"
            )


def policy_config(settings: Settings) -> DiffusionConfig:
    """LeRobot's diffusion config at our size; no download (no pretrained backbone)."""
    return DiffusionConfig(
        down_dims=settings.down_dims,
        horizon=settings.horizon,
        n_action_steps=settings.horizon // 2,
        drop_n_last_frames=settings.horizon // 2 - 1,  # horizon - n_action_steps - n_obs_steps + 1
        pretrained_backbone_weights=None,
        use_group_norm=True,
        device=settings.device,
        push_to_hub=False,
    )


def rank_schedule(settings: Settings, unet: torch.nn.Module) -> dp.RankSchedule:
    r_max = dp.max_rank(unet)
    r_min = max(1, math.floor(r_max * settings.r_min))
    return dp.RankSchedule(
        settings.decay,
        r_max=r_max,
        r_min=r_min,
        total_epochs=settings.decay_epochs or settings.epochs,
        tau=settings.tau if settings.decay in ("sigmoid", "exponential") else None,
        full_rank_margin=1,  # the sigmoid's first epochs at full rank, not r_max - 1
    )


def main(settings: Settings) -> dict:
    torch.manual_seed(settings.seed)
    cfg = policy_config(settings)
    meta = LeRobotDataset(settings.repo_id, root=settings.dataset_root).meta
    dataset = LeRobotDataset(
        settings.repo_id,
        root=settings.dataset_root,
        delta_timestamps=resolve_delta_timestamps(cfg, meta),
        video_backend="pyav",
    )
    policy: DiffusionPolicy = make_policy(cfg, ds_meta=dataset.meta)
    preprocessor, postprocessor = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)

    # DRIFT: the U-Net's Conv1d and ConvTranspose1d (its upsampling) layers become
    # rank-modulated; the optimizer preset is built over the modulated parameters.
    dp.modulate(policy.diffusion.unet, layers=(nn.Conv1d, nn.ConvTranspose1d))
    optimizer_preset = cfg.get_optimizer_preset()  # Adam, lr 1e-4, clipping at norm 10
    optimizer = optimizer_preset.build(policy.get_optim_params())
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=settings.batch_size,
        shuffle=True,
        drop_last=True,
        num_workers=settings.num_workers,
        generator=torch.Generator().manual_seed(settings.seed),
    )
    if len(loader) == 0:
        raise ValueError(
            f"--batch-size {settings.batch_size} is larger than the dataset ({len(dataset)} frames)"
        )
    lr_scheduler = cfg.get_scheduler_preset().build(optimizer, settings.epochs * len(loader))
    schedule = rank_schedule(settings, policy.diffusion.unet)
    ranks = dp.RankScheduler(
        policy.diffusion.unet, schedule, optimizer=optimizer, policy=settings.rank_policy
    )
    ranks.start()

    history = []
    policy.train()
    for epoch in range(settings.epochs):
        start, losses = time.perf_counter(), []
        for batch in loader:
            batch = preprocessor(batch)
            loss, _ = policy.forward(batch)  # LeRobot's own diffusion loss
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), optimizer_preset.grad_clip_norm)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            lr_scheduler.step()
            losses.append(loss.item())
        record = {
            "epoch": epoch + 1,
            "rank": ranks.rank,
            "trainable": dp.trainable_count(policy.diffusion.unet),
            "loss": sum(losses) / len(losses),
            "seconds": time.perf_counter() - start,
        }
        history.append(record)
        print(json.dumps(record), flush=True)
        ranks.step()  # the next epoch's rank; the optimizer follows

    out = Path(settings.out)
    policy.save_pretrained(out)  # loads into a plain DiffusionPolicy (see docs/lerobot.md)
    preprocessor.save_pretrained(out)
    postprocessor.save_pretrained(out)
    (out / "drift_history.json").write_text(json.dumps(history, indent=2) + "\n")
    print(f"saved the policy and its processors in {out}")
    return {"history": history, "policy": policy}


if __name__ == "__main__":
    main(tyro.cli(Settings))
