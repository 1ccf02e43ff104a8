"""The whole training step the DAgger loop runs, rank-modulated against plain, same run.

    python benchmarks/policy_step.py --preset unet-32 unet-64      # minutes
    python benchmarks/policy_step.py --preset unet-256 --rounds 7
    python benchmarks/policy_step.py --preset unet-32 --adam       # Adam implementations
    python benchmarks/policy_step.py --preset unet-32 --profile 64 # op tables of two steps
    python benchmarks/policy_step.py --preset unet-128 --phases    # where the step's time goes
    python benchmarks/policy_step.py --preset unet-32 unet-128 --macs  # arithmetic, no timing
    python benchmarks/policy_step.py --preset unet-128 --divisors 8 --policies uniform relative
    python benchmarks/policy_step.py --preset unet-128 --horizon 64 --batch 32
    python benchmarks/policy_step.py --preset unet-32 --divisors 1 8 --compile  # torch.compile

A step is what ``DaggerRunner`` times as training: ``zero_grad``, ``DiffusionPolicy.compute_loss``
(observation encoder, DDPM noising, the U-Net), ``backward``, the optimizer step and the EMA
update, on the reference policy with the MVS state observations (``agent_pos`` 10, relative
actions, ``environment_state`` 16), batch 64. Every configuration is its own copy of the same
initial policy with its own optimizer and EMA:

- ``plain``: the policy as built; ``plain (a second copy)`` is an A/A control;
- ``r = ...``: ``drift_policy.modulate(policy.noise_net, rank=r)`` (the uniform rank policy);
- ``relative r_max/d``: every layer at 1/d of its own full rank
  (``drift_policy.relative_ranks``), with ``--policies ... relative``.

``--compile`` adds, beside every configuration, a copy whose U-Net is compiled in place
(``nn.Module.compile()``, TorchInductor), timed against the same eager plain step; compilation
happens in the warm-up and is not timed.

``--horizon`` sets the prediction horizon (the U-Net's sequence length; ours is 16, LeRobot's
DiffusionPolicy defaults to 64).

Rounds interleave ``plain, A, plain, B, ...`` (see ``bench_timing.py``); one torch thread by
default, timed by the thread's CPU time. Inference is ``predict_action`` of the EMA policy (what
the loop acts and evaluates with) for one observation (a rollout) and ten (an evaluation
wave), and of the modulated policy itself. The goal column holds the project's targets for
the step ratio (:data:`GOALS`), where one is set for that size, horizon, batch and policy.

``--phases`` splits the step into what it runs one after the other: ``zero_grad``, the loss's
forward outside the U-Net (observation encoder, normaliser, DDPM noising, the loss itself), the
U-Net's forward (timed by hooks on ``noise_net``), ``backward``, the optimizer step and the
EMA update; per configuration the median milliseconds of each phase over the rounds (plain
and each configuration in turn, as above) and each phase's ratio to plain's. A phase whose time
does not fall with the rank is what keeps the step's ratio above the layers'.

``--macs`` times nothing: it counts the multiply-adds of the modulated layers in one training
step (forward, input gradient, weight or factor gradients; batch-norm, activations, the
encoder and the optimizer are left out), plain against the path each layer would take at each
rank (the rule picks the fewest multiply-adds, ``drift_policy.modulation.paths``). It shows
what arithmetic alone allows: a step ratio well below the layers' ratio needs plain kernels
that run less efficiently than ours, one well above it is per-call overhead.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

import drift_policy as dp
from drift_policy.diffusion import EMA, DiffusionPolicy, PolicyConfig
from drift_policy.modulation import PATH_CHOICES, set_compute_path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_timing as bt
import layer_macs as lm

ACTION_DIM, STATE_DIM = 10, 16


@dataclasses.dataclass(frozen=True)
class Size:
    """A U-Net size, named by its first width so it cannot be confused with the DAgger
    example's presets (``examples/dagger.py --preset cpu`` is ``unet-32``, ``cpu-large`` is
    ``unet-128``, ``paper`` is ``unet-512`` with a ResNet-18 image encoder)."""

    down_dims: tuple[int, ...]
    step_embed: int = 256


PRESETS = {
    "unet-16": Size((16, 32, 64), 16),  # for tests
    "unet-32": Size((32, 64, 128), 128),
    "unet-64": Size((64, 128, 256)),
    "unet-128": Size((128, 256, 512)),
    "unet-256": Size((256, 512, 1024)),
    "unet-512": Size((512, 1024, 2048)),
}
#: Targets for the step ratio, by (preset, horizon, batch, rank policy): {divisor d of r_max:
#: highest ratio allowed at r_max / d}. Full rank may cost at most 2 % more than plain; below
#: it, the step should shrink with the rank as far as the layers' arithmetic (``--macs``) lets.
GOALS: dict[tuple[str, int, int, str], dict[int, float]] = {
    ("unet-32", 16, 64, "uniform"): {1: 1.02, 2: 1.02, 4: 1.02, 8: 0.95},
    ("unet-32", 16, 64, "relative"): {8: 0.88},
    ("unet-64", 16, 64, "uniform"): {1: 1.02, 2: 1.02, 4: 1.02, 8: 1.02},
    ("unet-128", 16, 64, "uniform"): {1: 1.02, 8: 0.75},
    ("unet-128", 16, 64, "relative"): {8: 0.68},
    ("unet-128", 64, 32, "uniform"): {8: 0.85},
    ("unet-128", 64, 32, "relative"): {8: 0.75},
    ("unet-256", 16, 64, "uniform"): {1: 1.02, 8: 0.65},
}


def goals_for(name: str, args: Args, policy_name: str) -> dict[int, float]:
    """The targets that apply to this preset, horizon, batch and policy (often none)."""
    return GOALS.get((name, args.horizon, args.batch, policy_name), {})


DEFAULT_DIVISORS = (1, 2, 4, 8)
ADAM = {"for-loop": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}


@dataclasses.dataclass
class Args:
    preset: tuple[str, ...] = ("unet-32",)
    batch: int = 64
    rounds: int = 9
    threads: int = 1
    adam_impl: str = "fused"
    divisors: tuple[int, ...] = DEFAULT_DIVISORS
    policies: tuple[str, ...] = ("uniform",)
    horizon: int = 16
    inference: bool = True
    adam: bool = False
    profile: int | None = None
    phases: bool = False
    macs: bool = False
    compile: bool = False
    path: str = "auto"
    markdown: str | None = None
    seed: int = 0
    device: str = "cpu"


@dataclasses.dataclass
class Config:
    name: str
    policy: DiffusionPolicy
    optimizer: torch.optim.Optimizer
    ema: EMA
    rank: int | None = None
    policy_name: str = "uniform"


def make_policy(size: Size, seed: int, device: torch.device, horizon: int = 16) -> DiffusionPolicy:
    torch.manual_seed(seed)
    config = PolicyConfig(
        pred_horizon=horizon,
        action_dim=ACTION_DIM,
        obs_shapes={"agent_pos": (ACTION_DIM,), "environment_state": (STATE_DIM,)},
        down_dims=size.down_dims,
        diffusion_step_embed_dim=size.step_embed,
        action_reference="agent_pos",
        relative_action_dims=tuple(range(ACTION_DIM - 1)),
        hidden_state_dims={"agent_pos": (ACTION_DIM - 1,)},
    )
    policy = DiffusionPolicy(config)
    g = torch.Generator().manual_seed(seed)
    obs = {
        "agent_pos": torch.rand(512, 2, ACTION_DIM, generator=g) * 2 - 1,
        "environment_state": torch.rand(512, 2, STATE_DIM, generator=g) * 2 - 1,
    }
    action = obs["agent_pos"][:, -1:] + 0.1 * torch.randn(512, horizon, ACTION_DIM, generator=g)
    policy.fit_normalizer({"obs": obs, "action": action})
    return policy.to(device)


def make_batch(batch: int, seed: int, device: torch.device, horizon: int = 16) -> dict:
    g = torch.Generator().manual_seed(seed + 1)
    obs = {
        "agent_pos": torch.rand(batch, 2, ACTION_DIM, generator=g) * 2 - 1,
        "environment_state": torch.rand(batch, 2, STATE_DIM, generator=g) * 2 - 1,
    }
    action = obs["agent_pos"][:, -1:] + 0.1 * torch.randn(batch, horizon, ACTION_DIM, generator=g)
    return {"obs": {k: v.to(device) for k, v in obs.items()}, "action": action.to(device)}


def build(
    base: DiffusionPolicy,
    rank: int | None,
    adam: str,
    name: str,
    device: torch.device,
    path: str = "auto",
    policy_name: str = "uniform",
    compile_net: bool = False,
) -> Config:
    policy = copy.deepcopy(base)
    if rank is not None:
        modulate_at(policy.noise_net, rank, policy_name)
        set_compute_path(policy.noise_net, path)
    if compile_net:
        policy.noise_net.compile()  # in place: parameter names and the EMA's pairing unchanged
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-4, **ADAM[adam])
    return Config(name, policy, optimizer, EMA(policy), rank, policy_name)


def modulate_at(net: torch.nn.Module, rank: int, policy_name: str) -> None:
    """Modulate ``net`` at the scheduled rank ``rank`` under a rank policy."""
    if policy_name == "uniform":
        dp.modulate(net, rank=rank)
        return
    dp.modulate(net)
    dp.set_rank(net, dp.relative_ranks(net, rank / dp.max_rank(net)), optimizer=None)


def step_fn(config: Config, batch: dict, device: torch.device) -> Callable[[], bt.Timing]:
    generator = torch.Generator(device=device).manual_seed(0)

    def step() -> None:
        config.optimizer.zero_grad(set_to_none=True)
        loss = config.policy.compute_loss(batch, generator=generator)
        loss.backward()
        config.optimizer.step()
        config.ema.update(config.policy)

    return lambda: bt.timed(step, device)


def act_fn(policy: torch.nn.Module, obs: dict, device: torch.device) -> Callable[[], bt.Timing]:
    generator = torch.Generator(device=device).manual_seed(0)

    def act() -> None:
        with torch.no_grad():
            policy.predict_action(obs, generator=generator)

    return lambda: bt.timed(act, device)


def ranks_of(base: DiffusionPolicy, divisors: tuple[int, ...]) -> tuple[int, list[int]]:
    top = dp.max_rank(dp.modulate(copy.deepcopy(base.noise_net)))
    return top, sorted({max(1, top // d) for d in divisors}, reverse=True)


def rank_configs(
    base: DiffusionPolicy, args: Args, top: int, ranks: list[int], device: torch.device
) -> list[Config]:
    """A modulated copy of ``base`` per rank policy and rank (``args.policies``, ``ranks``);
    every policy is full rank at r_max, so only the uniform one is built there."""
    configs = []
    for policy_name in args.policies:
        for r in ranks:
            if policy_name != "uniform" and r == top:
                continue
            label = f"r = {r}" if policy_name == "uniform" else f"{policy_name} {r}/{top}"
            configs.append(build(base, r, args.adam_impl, label, device, args.path, policy_name))
    return configs


def run_preset(name: str, args: Args, device: torch.device) -> tuple[list[str], dict]:
    size = PRESETS[name]
    base = make_policy(size, args.seed, device, args.horizon)
    batch = make_batch(args.batch, args.seed, device, args.horizon)
    top, ranks = ranks_of(base, args.divisors)
    plain = build(base, None, args.adam_impl, "plain", device)
    configs = [
        build(base, None, args.adam_impl, "plain (a second copy)", device),
        *rank_configs(base, args, top, ranks, device),
    ]
    if args.compile:
        eager = [(c.rank, c.name, c.policy_name) for c in configs[1:]]
        for r, label, policy_name in [(None, "plain", "uniform"), *eager]:
            configs.append(
                build(base, r, args.adam_impl, f"{label}, compiled", device, args.path,
                      policy_name, compile_net=True)
            )  # fmt: skip
    steps = {c.name: step_fn(c, batch, device) for c in [plain, *configs]}
    for run in steps.values():  # warm-up: allocator, oneDNN primitives
        run()
        run()
    clock = bt.clock_for(device)
    timing = bt.interleaved(steps["plain"], {c.name: steps[c.name] for c in configs},
                            args.rounds, clock)  # fmt: skip
    lines = [
        f"### policy_step: {name}, U-Net {size.down_dims}, batch {args.batch}, horizon "
        f"{args.horizon}, r_max = {top}",
        "",
        f"plain step {timing['plain']['median_s'] * 1e3:.1f} ms (median); Adam "
        f"{args.adam_impl}; {args.rounds} rounds"
        + ("" if args.path == "auto" else f"; every factored layer forced to {args.path!r}"),
        "",
        "| configuration | rank | step ms | ratio to plain (median) | 25-75% | other clock | "
        "best / best | goal |",
        "|---|---|---|---|---|---|---|---|",
    ]
    results: dict = {"r_max": top, "timing": timing, "goals": {}}
    for config in [plain, *configs]:
        t = timing[config.name]
        goals = goals_for(name, args, config.policy_name)
        divisor = None if config.rank is None else next(
            (d for d in goals if max(1, top // d) == config.rank), None
        )  # fmt: skip
        goal = "" if divisor is None else f"<= {goals[divisor]:.2f}: " + (
            "met"
            if t["ratio"] <= goals[divisor]
            else f"missed by {t['ratio'] - goals[divisor]:.3f}"
        )  # fmt: skip
        if divisor is not None:
            results["goals"][config.name] = (goals[divisor], t["ratio"])
        label = "-" if config.rank is None else (
            "r_max" if config.rank == top else f"r_max/{top // config.rank}"
        )  # fmt: skip
        if config.policy_name != "uniform":
            label += " of each layer's own"
        lines.append(
            f"| {config.name} | {label} | {t['median_s'] * 1e3:.1f} | {t['ratio']:.3f} | "
            f"{bt.spread(t)} | {t['ratio_other']:.3f} | {t['best_ratio']:.3f} | {goal} |"
        )
    if args.inference:
        uniform = [c for c in configs[1:] if c.policy_name == "uniform"]
        low = min(uniform, key=lambda c: abs(c.rank - top // 8))
        for count in (1, 10):
            obs = {k: v[:count] for k, v in batch["obs"].items()}
            acts = {
                f"EMA of modulated r = {low.rank}": act_fn(low.ema.averaged, obs, device),
                f"EMA of modulated r = {top}": act_fn(configs[1].ema.averaged, obs, device),
                f"modulated policy itself, r = {low.rank}": act_fn(low.policy, obs, device),
            }
            reference = act_fn(plain.ema.averaged, obs, device)
            for run in [reference, *acts.values()]:
                run()
            inference = bt.interleaved(reference, acts, args.rounds, clock)
            results[f"inference_{count}"] = inference
            lines += [
                "",
                f"| predict_action, {count} observation(s) | ms | ratio to the plain EMA "
                "policy | 25-75% | other clock |",
                "|---|---|---|---|---|",
            ]
            for key, t in inference.items():
                label = "plain EMA policy" if key == "plain" else key
                lines.append(
                    f"| {label} | {t['median_s'] * 1e3:.2f} | {t['ratio']:.3f} | "
                    f"{bt.spread(t)} | {t['ratio_other']:.3f} |"
                )
    return lines, results


def adam_comparison(name: str, args: Args, device: torch.device) -> list[str]:
    """Every Adam implementation for plain and for modulated (r_max/8) training, all timed
    against the plain for-loop Adam."""
    size = PRESETS[name]
    base = make_policy(size, args.seed, device, args.horizon)
    batch = make_batch(args.batch, args.seed, device, args.horizon)
    top, _ = ranks_of(base, ())
    low = max(1, top // 8)
    reference = build(base, None, "for-loop", "plain, for-loop", device)
    configs = [build(base, None, impl, f"plain, {impl}", device) for impl in ("foreach", "fused")]
    configs += [build(base, low, impl, f"r = {low}, {impl}", device) for impl in ADAM]
    steps = {c.name: step_fn(c, batch, device) for c in [reference, *configs]}
    for run in steps.values():
        run()
        run()
    timing = bt.interleaved(steps[reference.name], {c.name: steps[c.name] for c in configs},
                            args.rounds, bt.clock_for(device))  # fmt: skip
    lines = [
        f"### Adam implementations: {name}, batch {args.batch}, r_max/8 = {low}",
        "",
        "| configuration | step ms | ratio to plain for-loop Adam (median) | 25-75% |",
        "|---|---|---|---|",
    ]
    for key, t in timing.items():
        label = reference.name if key == "plain" else key
        lines.append(f"| {label} | {t['median_s'] * 1e3:.1f} | {t['ratio']:.3f} | {bt.spread(t)} |")
    return lines


def layer_multiply_adds(policy: DiffusionPolicy, batch: dict) -> tuple[int, int, int]:
    """(plain, modulated, layer calls): multiply-adds of the modulated layers of
    ``policy.noise_net`` in one training step at their current ranks, and as plain layers
    (:func:`layer_macs.step_multiply_adds`)."""
    return lm.step_multiply_adds(
        policy.noise_net,
        lambda: policy.compute_loss(batch, generator=torch.Generator().manual_seed(0)),
    )


def multiply_adds(name: str, args: Args, device: torch.device) -> tuple[list[str], dict]:
    """The modulated layers' multiply-adds per training step at each rank, against plain."""
    size = PRESETS[name]
    base = make_policy(size, args.seed, device, args.horizon)
    batch = make_batch(args.batch, args.seed, device, args.horizon)
    top, ranks = ranks_of(base, args.divisors)
    lines = [
        f"### Multiply-adds of the modulated layers: {name}, U-Net {size.down_dims}, batch "
        f"{args.batch}, horizon {args.horizon}, r_max = {top}",
        "",
        "| policy | rank | calls | plain GMAC | modulated GMAC | ratio | layers at >= 1/2 of "
        "their full rank | goal for the step |",
        "|---|---|---|---|---|---|---|---|",
    ]
    results: dict = {}
    for policy_name in args.policies:
        for rank in ranks:
            if policy_name != "uniform" and rank == top:
                continue
            policy = copy.deepcopy(base)
            modulate_at(policy.noise_net, rank, policy_name)
            plain, modulated, calls = layer_multiply_adds(policy, batch)
            layers = [layer for _, layer in dp.modulated_layers(policy.noise_net)]
            high = sum(2 * int(m.rank) >= min(m.spec.matrix_shape) for m in layers)
            divisor = top // rank if top % rank == 0 else None
            goals = goals_for(name, args, policy_name)
            goal = f"<= {goals[divisor]:.2f}" if divisor in goals else ""
            results[(policy_name, rank)] = {"plain": plain, "modulated": modulated, "calls": calls}
            label = "r_max" if rank == top else f"r_max/{top // rank}" if divisor else str(rank)
            lines.append(
                f"| {policy_name} | {label} = {rank} | {calls} | {plain / 1e9:.3f} | "
                f"{modulated / 1e9:.3f} | {modulated / plain:.3f} | {high} of {len(layers)} | "
                f"{goal} |"
            )
    return lines, results


PHASES = ("zero_grad", "loss outside the U-Net", "U-Net forward", "backward", "optimizer", "EMA")


def phase_fn(config: Config, batch: dict, device: torch.device) -> Callable[[], list[float]]:
    """One training step whose phases (:data:`PHASES`) are timed one by one, on the clock
    :func:`bench_timing.clock_for` picks."""
    generator = torch.Generator(device=device).manual_seed(0)
    clock = time.thread_time if bt.clock_for(device) else time.perf_counter
    net_marks: list[float] = []

    def mark(*_: object) -> None:
        bt.sync(device)
        net_marks.append(clock())

    config.policy.noise_net.register_forward_pre_hook(mark)
    config.policy.noise_net.register_forward_hook(mark)

    def step() -> list[float]:
        net_marks.clear()
        bt.sync(device)
        t0 = clock()
        config.optimizer.zero_grad(set_to_none=True)
        bt.sync(device)
        t1 = clock()
        loss = config.policy.compute_loss(batch, generator=generator)
        bt.sync(device)
        t2 = clock()
        loss.backward()
        bt.sync(device)
        t3 = clock()
        config.optimizer.step()
        bt.sync(device)
        t4 = clock()
        config.ema.update(config.policy)
        bt.sync(device)
        t5 = clock()
        net = net_marks[1] - net_marks[0] if len(net_marks) == 2 else float("nan")
        return [t1 - t0, t2 - t1 - net, net, t3 - t2, t4 - t3, t5 - t4]

    return step


def phase_tables(name: str, args: Args, device: torch.device) -> tuple[list[str], dict]:
    """Median milliseconds of each phase of the step, plain and every configuration, timed in
    turn round by round, and each phase's ratio to plain's."""
    size = PRESETS[name]
    base = make_policy(size, args.seed, device, args.horizon)
    batch = make_batch(args.batch, args.seed, device, args.horizon)
    top, ranks = ranks_of(base, args.divisors)
    configs = [
        build(base, None, args.adam_impl, "plain", device),
        *rank_configs(base, args, top, ranks, device),
    ]
    steps = {c.name: phase_fn(c, batch, device) for c in configs}
    for run in steps.values():
        run()
        run()
    times: dict[str, list[list[float]]] = {k: [] for k in steps}
    for _ in range(args.rounds):
        for key, run in steps.items():
            times[key].append(run())
    medians = {
        key: [statistics.median(t[i] for t in rows) for i in range(len(PHASES))]
        for key, rows in times.items()
    }
    totals = {key: statistics.median(sum(t) for t in rows) for key, rows in times.items()}
    plain = medians["plain"]
    lines = [
        f"### Phases of the step: {name}, U-Net {size.down_dims}, batch {args.batch}, horizon "
        f"{args.horizon}, r_max = {top}, {args.rounds} rounds",
        "",
        "Median ms per phase (ratio to plain's median of that phase).",
        "",
        "| configuration | " + " | ".join(PHASES) + " | step |",
        "|---|" + "---|" * (len(PHASES) + 1),
    ]
    for key, values in medians.items():
        cells = [
            f"{v * 1e3:.1f}" + ("" if key == "plain" else f" ({v / p:.2f})")
            for v, p in zip(values, plain, strict=True)
        ]
        total = totals[key] * 1e3
        ratio = "" if key == "plain" else f" ({totals[key] / totals['plain']:.3f})"
        lines.append(f"| {key} | " + " | ".join(cells) + f" | {total:.1f}{ratio} |")
    return lines, {"medians_s": medians, "step_s": totals, "phases": PHASES}


def profile_tables(name: str, rank: int, args: Args, device: torch.device) -> list[str]:
    """torch.profiler op tables (self CPU time) of one plain and one modulated step."""
    from torch.profiler import ProfilerActivity, profile

    size = PRESETS[name]
    base = make_policy(size, args.seed, device, args.horizon)
    batch = make_batch(args.batch, args.seed, device, args.horizon)
    lines = []
    for config in (
        build(base, None, args.adam_impl, "plain", device),
        build(base, rank, args.adam_impl, f"r = {rank}", device, args.path),
    ):
        run = step_fn(config, batch, device)
        for _ in range(3):
            run()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(3):
                run()
        table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=22)
        lines += [f"### Profile: {name}, {config.name} (3 steps)", "", "```", table, "```", ""]
    return lines


def main(args: Args) -> dict:
    started = time.perf_counter()
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    for name in args.preset:
        if name not in PRESETS:
            raise SystemExit(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    threads = torch.get_num_threads() if device.type == "cpu" else "n/a"
    lines = [
        f"## policy_step on {bt.machine(device)}, torch {torch.__version__}, {threads} thread(s),"
        f" timed by {'thread CPU time' if bt.clock_for(device) else 'wall clock'}; "
        f"load average at the start {bt.load_average()}",
        "",
    ]
    results: dict = {}
    for name in args.preset:
        if args.profile is not None:
            lines += profile_tables(name, args.profile, args, device)
            continue
        if args.adam:
            lines += [*adam_comparison(name, args, device), ""]
            continue
        if args.phases:
            table, results[name] = phase_tables(name, args, device)
            lines += [*table, ""]
            continue
        if args.macs:
            table, results[name] = multiply_adds(name, args, device)
            lines += [*table, ""]
            continue
        table, results[name] = run_preset(name, args, device)
        lines += [*table, ""]
    results["text"] = bt.finish(lines, started, args.markdown)
    return results


def parse(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--preset", nargs="+", default=list(Args.preset), choices=sorted(PRESETS))
    parser.add_argument("--batch", type=int, default=Args.batch, help="training batch size")
    parser.add_argument("--rounds", type=int, default=Args.rounds, help="interleaved rounds")
    parser.add_argument("--threads", type=int, default=Args.threads, help="torch CPU threads")
    parser.add_argument("--adam-impl", choices=sorted(ADAM), default=Args.adam_impl,
                        help="Adam implementation of every configuration")  # fmt: skip
    parser.add_argument("--divisors", type=int, nargs="+", default=list(Args.divisors),
                        help="ranks r_max / d to time")  # fmt: skip
    parser.add_argument("--policies", nargs="+", default=list(Args.policies),
                        choices=["uniform", "relative"],
                        help="rank policies to time at each rank")  # fmt: skip
    parser.add_argument("--horizon", type=int, default=Args.horizon,
                        help="prediction horizon (the U-Net's sequence length)")  # fmt: skip
    parser.add_argument("--no-inference", dest="inference", action="store_false",
                        help="skip the predict_action tables")  # fmt: skip
    parser.add_argument("--adam", action="store_true",
                        help="compare the Adam implementations instead")  # fmt: skip
    parser.add_argument("--profile", type=int, default=None, metavar="RANK",
                        help="print op tables of a plain and a rank-RANK step instead")  # fmt: skip
    parser.add_argument("--phases", action="store_true",
                        help="time each phase of the step instead")  # fmt: skip
    parser.add_argument("--macs", action="store_true",
                        help="count the layers' multiply-adds instead (no timing)")  # fmt: skip
    parser.add_argument("--compile", action="store_true",
                        help="also time each configuration with its U-Net compiled")  # fmt: skip
    parser.add_argument("--path", choices=PATH_CHOICES, default=Args.path,
                        help="force every factored layer to one compute path")  # fmt: skip
    parser.add_argument("--markdown", default=None, help="also write the tables to this file")
    parser.add_argument("--seed", type=int, default=Args.seed)
    parser.add_argument("--device", default=Args.device)
    ns = parser.parse_args(argv)
    return Args(
        **{
            **vars(ns),
            "preset": tuple(ns.preset),
            "divisors": tuple(ns.divisors),
            "policies": tuple(ns.policies),
        }
    )


if __name__ == "__main__":
    main(parse())
