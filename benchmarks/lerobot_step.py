"""LeRobot's own training step on its DiffusionPolicy, rank-modulated against plain, same run.

    .venv-lerobot/bin/python benchmarks/lerobot_step.py                      # minutes
    .venv-lerobot/bin/python benchmarks/lerobot_step.py --horizon 16 --rounds 9
    .venv-lerobot/bin/python benchmarks/lerobot_step.py --macs --divisors 1 8  # arithmetic

A step is what ``lerobot-train`` does per batch: ``policy.forward`` (LeRobot's diffusion loss),
``backward``, gradient clipping at the optimizer preset's norm, the preset's Adam step and
``zero_grad``. The policy reads our state observations (``observation.state`` 10,
``observation.environment_state`` 16, 10 actions), LeRobot's default horizon 64 and
n_obs_steps 2, ``down_dims`` (128, 256, 512), batch 32. Each variant is its own copy of the
same initial policy with its own optimizer:

- ``plain``, and ``plain (a second copy)`` as an A/A control;
- ``uniform r_max/d``: every modulated layer at rank ``min(r_max / d, its own full rank)``;
- ``relative r_max/d``: every layer at 1/d of its own full rank.

The U-Net's Conv1d and ConvTranspose1d layers are modulated. Rounds interleave plain with
each variant (``bench_timing.py``); one torch thread, timed by the thread's CPU time. The goal
for the best rank policy at r_max / 8, horizon 64, (128, 256, 512), batch 32: at most 0.75
of plain.

``--macs`` times nothing: it counts the modulated layers' multiply-adds in one LeRobot training
step, each variant against plain (``layer_macs.py``), the floor that arithmetic puts under the
step's ratio.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from torch import nn

import drift_policy as dp

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_timing as bt
import layer_macs as lm

GOAL = 0.75  # at r_max / 8 with the best rank policy (horizon 64, (128, 256, 512), batch 32)


def make_policy(down_dims: tuple[int, ...], horizon: int, seed: int = 0) -> DiffusionPolicy:
    """LeRobot's DiffusionPolicy on our state observations (agent_pos, environment_state),
    without any download (the tests build theirs here too)."""
    config = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(10,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(16,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(10,))},
        down_dims=down_dims,
        horizon=horizon,
        n_action_steps=horizon // 2,
        drop_n_last_frames=horizon // 2 - 1,
        pretrained_backbone_weights=None,
        device="cpu",
        push_to_hub=False,
    )
    torch.manual_seed(seed)
    return DiffusionPolicy(config)


def batch_of(policy: DiffusionPolicy, size: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    cfg = policy.config
    return {
        "observation.state": torch.randn(size, cfg.n_obs_steps, 10, generator=g),
        "observation.environment_state": torch.randn(size, cfg.n_obs_steps, 16, generator=g),
        "action": torch.randn(size, cfg.horizon, 10, generator=g),
        "action_is_pad": torch.zeros(size, cfg.horizon, dtype=torch.bool),
    }


def stepper(policy: DiffusionPolicy, batch: dict[str, torch.Tensor]):
    """One LeRobot training step of ``policy`` (its own optimizer preset), timed."""
    preset = policy.config.get_optimizer_preset()
    optimizer = preset.build(policy.get_optim_params())
    device = torch.device("cpu")

    def step() -> None:
        loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), preset.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    step()  # warm-up: Adam's state, the allocator
    return lambda: bt.timed(step, device)


MODULATED = (nn.Conv1d, nn.ConvTranspose1d)


def variants_of(base: DiffusionPolicy, policies: list[str], divisors: list[int]):
    """(name, policy) of every modulated copy of ``base``: each rank policy at each r_max / d."""
    for policy_name in policies:
        for divisor in divisors:
            policy = copy.deepcopy(base)
            unet = dp.modulate(policy.diffusion.unet, layers=MODULATED)
            r_max = dp.max_rank(unet)
            if policy_name == "uniform":
                dp.set_rank(unet, r_max // divisor, optimizer=None)
            else:
                dp.set_rank(unet, dp.relative_ranks(unet, 1 / divisor), optimizer=None)
            trainable = dp.trainable_count(policy)
            yield f"{policy_name} r_max/{divisor} ({trainable:,} trainable)", policy


def goal_for(name: str, args: argparse.Namespace) -> str:
    at_goal_size = (
        args.horizon == 64 and args.batch == 32 and tuple(args.down_dims) == (128, 256, 512)
    )
    return f"<= {GOAL}" if "r_max/8" in name and at_goal_size else ""


def multiply_adds(base: DiffusionPolicy, batch: dict, args: argparse.Namespace) -> list[str]:
    """The table of ``--macs``: per variant, the modulated layers' multiply-adds per step."""
    lines = [
        "| variant | calls | plain GMAC | modulated GMAC | ratio | goal for the step |",
        "|---|---|---|---|---|---|",
    ]
    for name, policy in variants_of(base, args.policies, args.divisors):
        plain, modulated, calls = lm.step_multiply_adds(
            policy.diffusion.unet, lambda policy=policy: policy.forward(batch)
        )
        lines.append(
            f"| {name} | {calls} | {plain / 1e9:.3f} | {modulated / 1e9:.3f} | "
            f"{modulated / plain:.3f} | {goal_for(name, args)} |"
        )
    return lines


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--down-dims", type=int, nargs="+", default=[128, 256, 512])
    parser.add_argument("--horizon", type=int, default=64)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--divisors", type=int, nargs="+", default=[8])
    parser.add_argument("--policies", nargs="+", default=["uniform", "relative"])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--macs", action="store_true", help="count the layers' multiply-adds instead (no timing)"
    )
    parser.add_argument("--markdown", help="also write the report to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    base = make_policy(tuple(args.down_dims), args.horizon)
    batch = batch_of(base, args.batch)
    if args.macs:
        lines = [
            f"Multiply-adds of the modulated layers in LeRobot's DiffusionPolicy training step, "
            f"down_dims {tuple(args.down_dims)}, horizon {args.horizon}, batch {args.batch}",
            "",
            *multiply_adds(base, batch, args),
        ]
        return bt.finish(lines, started, args.markdown)
    variants = {"plain (a second copy)": stepper(copy.deepcopy(base), batch)}
    for name, policy in variants_of(base, args.policies, args.divisors):
        variants[name] = stepper(policy, batch)
    r_max = dp.max_rank(policy.diffusion.unet)  # every variant's: the layers' full ranks
    plain = stepper(copy.deepcopy(base), batch)
    clock = bt.clock_for(torch.device("cpu"))
    found = bt.interleaved(plain, variants, args.rounds, clock)
    total = sum(p.numel() for p in base.parameters() if p.requires_grad)
    lines = [
        f"LeRobot DiffusionPolicy training step, down_dims {tuple(args.down_dims)}, horizon "
        f"{args.horizon}, batch {args.batch}, r_max {r_max}; {args.rounds} rounds, "
        f"{args.threads} thread(s), {'thread CPU time' if clock else 'wall clock'}",
        f"machine: {bt.machine(torch.device('cpu'))}; torch {torch.__version__}",
        "",
        "| variant | step (s) | ratio to plain (median) | 25-75% | wall-clock ratio | goal |",
        "|---|---|---|---|---|---|",
        f"| plain ({total:,} trainable) | {found['plain']['median_s']:.3f} | 1.00 | | | |",
    ]
    for name, t in found.items():
        if name == "plain":
            continue
        lines.append(
            f"| {name} | {t['median_s']:.3f} | {t['ratio']:.3f} | {bt.spread(t)} | "
            f"{t['ratio_other']:.3f} | {goal_for(name, args)} |"
        )
    return bt.finish(lines, started, args.markdown)


if __name__ == "__main__":
    main()
