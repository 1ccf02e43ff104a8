"""Training-step time and memory of a rank-modulated U-Net against the plain one, same run.

    python benchmarks/rank_step.py --preset unet-256                 # 2-core CPU, minutes
    python benchmarks/rank_step.py --preset unet-512 --device cuda   # the paper's size, on a GPU
    python benchmarks/rank_step.py --preset unet-32 --check-paths    # every path of every layer

One process, one U-Net (drift_policy's ConditionalUnet1D; the presets are named by its first
width: ``unet-32`` is (32, 64, 128), ``unet-512`` the paper's (512, 1024, 2048)), one batch, Adam
everywhere. Every configuration is its own copy of the same initial network:

- ``plain``: the network as built;
- ``floor (issue)``: plain, with every Conv1d weight's requires_grad off (biases trainable);
- ``floor (ours)``: modulated at full rank with every modulated weight frozen (our layer adds a
  trainable bias outside a frozen convolution, which PyTorch's CPU convolution does not);
- ``r_max``, ``r_max/2``, ``r_max/4``, ``r_max/8``, ``r_max/32``: modulated at that rank, each
  layer on the path the multiply-add rule picks (``drift_policy.modulation.paths``).

A training step is zero_grad, forward, MSE loss, backward, Adam step (the whole step the DAgger
loop runs, with the policy's encoder and the EMA, is ``benchmarks/policy_step.py``). Rounds
interleave ``plain, A, plain, B, ...`` (``bench_timing.py``); the table quotes the median ratio
over rounds and its 25-75% spread. ``plain (a second copy)`` is an A/A control that shows the
measurement's noise. Memory is tensor accounting (exact, the same on any device): gradients
plus optimizer state, and the activations saved for backward; on CUDA also
``torch.cuda.max_memory_allocated`` over a step.

``--check-paths`` times, for every distinct layer shape and rank, a forward and backward pass of
the plain layer and of each compute path in isolation, and reports how much the rule's choice
loses against the measured-fastest path.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

import drift_policy as dp
from drift_policy.diffusion.unet import ConditionalUnet1D
from drift_policy.modulation import paths

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_timing as bt

ACTION_DIM = 10  # the MVS look-at action space
COND_DIM = 2 * ACTION_DIM  # two frames of proprioception
# Named by the first width, so they cannot be confused with examples/dagger.py's presets.
PRESETS = {
    "unet-16": {"down_dims": (16, 32, 64), "batch": 8, "horizon": 16},  # for tests
    "unet-32": {"down_dims": (32, 64, 128), "batch": 64, "horizon": 16},
    "unet-64": {"down_dims": (64, 128, 256), "batch": 64, "horizon": 16},
    "unet-128": {"down_dims": (128, 256, 512), "batch": 64, "horizon": 16},
    "unet-256": {"down_dims": (256, 512, 1024), "batch": 64, "horizon": 16},
    "unet-512": {"down_dims": (512, 1024, 2048), "batch": 256, "horizon": 16},
}
RANK_DIVISORS = (1, 2, 4, 8, 32)


@dataclasses.dataclass
class Args:
    preset: str = "unet-256"
    device: str = "cpu"
    rounds: int = 9
    warmup: int = 1
    threads: int = 1
    batch: int | None = None  # None: the preset's
    inference: bool = True
    check_paths: bool = False
    paths_only: bool = False
    markdown: str | None = None
    seed: int = 0


@dataclasses.dataclass
class Config:
    name: str
    model: nn.Module
    optimizer: torch.optim.Optimizer
    rank: int | None = None


def build_configs(base: nn.Module, device: torch.device) -> tuple[Config, list[Config], int]:
    """The plain configuration, the others, and r_max."""

    def optimizer(model: nn.Module) -> torch.optim.Optimizer:
        return torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def fresh() -> nn.Module:
        return copy.deepcopy(base).to(device)

    plain = fresh()
    top = dp.max_rank(dp.modulate(copy.deepcopy(base)))
    floor_issue = fresh()
    for module in floor_issue.modules():
        if isinstance(module, nn.Conv1d):
            module.weight.requires_grad_(False)
    floor_ours = dp.modulate(fresh())
    for _, layer in dp.modulated_layers(floor_ours):
        layer.weight.requires_grad_(False)
    twin = fresh()
    configs = [
        Config("plain (a second copy)", twin, optimizer(twin)),
        Config("floor (issue)", floor_issue, optimizer(floor_issue)),
        Config("floor (ours)", floor_ours, optimizer(floor_ours)),
    ]
    for div in RANK_DIVISORS:
        rank = top // div
        model = dp.modulate(fresh(), rank=rank)
        label = "r_max" if div == 1 else f"r_max/{div}"
        configs.append(Config(f"{label} = {rank}", model, optimizer(model), rank))
    return Config("plain", plain, optimizer(plain)), configs, top


def make_batch(preset: dict, device: torch.device, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    b, h = preset["batch"], preset["horizon"]
    sample = torch.randn(b, h, ACTION_DIM, generator=g)
    timestep = torch.randint(0, 100, (b,), generator=g)
    cond = torch.randn(b, COND_DIM, generator=g)
    target = torch.randn(b, h, ACTION_DIM, generator=g)
    return tuple(t.to(device) for t in (sample, timestep, cond, target))


def train_step(config: Config, batch: tuple[torch.Tensor, ...], device: torch.device) -> bt.Timing:
    sample, timestep, cond, target = batch

    def step() -> None:
        config.optimizer.zero_grad(set_to_none=True)
        loss = nn.functional.mse_loss(config.model(sample, timestep, cond), target)
        loss.backward()
        config.optimizer.step()

    elapsed = bt.timed(step, device)
    config.optimizer.zero_grad(set_to_none=True)  # free the gradients between timed steps
    return elapsed


def forward_step(model: nn.Module, batch: tuple[torch.Tensor, ...], device: torch.device):
    sample, timestep, cond, _ = batch

    def forward() -> None:
        with torch.no_grad():
            model(sample, timestep, cond)

    return bt.timed(forward, device)


def tensor_accounting(config: Config, batch: tuple[torch.Tensor, ...]) -> dict[str, int]:
    """Trainable numbers, gradient + optimizer-state numbers and bytes, saved activations."""
    sample, timestep, cond, target = batch
    saved: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        saved[storage.data_ptr()] = storage.nbytes()
        return t

    config.optimizer.zero_grad(set_to_none=True)
    cuda = sample.device.type == "cuda"
    if cuda:  # the peak of one step above what is held between steps
        torch.cuda.synchronize(sample.device)
        torch.cuda.reset_peak_memory_stats(sample.device)
        held = torch.cuda.memory_allocated(sample.device)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = nn.functional.mse_loss(config.model(sample, timestep, cond), target)
    loss.backward()
    config.optimizer.step()
    peak = torch.cuda.max_memory_allocated(sample.device) - held if cuda else 0
    params = [p for g in config.optimizer.param_groups for p in g["params"]]
    grads = sum(p.grad.numel() for p in params if p.grad is not None)
    grad_bytes = sum(p.grad.numel() * p.grad.element_size() for p in params if p.grad is not None)
    state = [
        v
        for s in config.optimizer.state.values()
        for v in s.values()
        if isinstance(v, torch.Tensor) and v.dim() > 0
    ]
    config.optimizer.zero_grad(set_to_none=True)
    return {
        "trainable": dp.trainable_count(config.model),
        "optimizer_state_numbers": sum(v.numel() for v in state),
        "grad_state_bytes": grad_bytes + sum(v.numel() * v.element_size() for v in state),
        "gradient_numbers": grads,
        "activation_bytes": sum(saved.values()),
        "cuda_peak_bytes": peak,
        "weight_bytes": sum(
            t.numel() * t.element_size()
            for t in [*config.model.parameters(), *config.model.buffers()]
        ),
    }


def layer_inputs(
    model: nn.Module, batch: tuple[torch.Tensor, ...]
) -> dict[str, tuple[tuple[int, ...], bool]]:
    """Input shape and requires_grad of every modulated layer, from one training forward."""
    seen: dict[str, tuple[tuple[int, ...], bool]] = {}
    hooks = []
    for name, layer in dp.modulated_layers(model):

        def record(module, args, output, name=name):
            seen.setdefault(name, (tuple(args[0].shape), bool(args[0].requires_grad)))

        hooks.append(layer.register_forward_hook(record))
    sample, timestep, cond, _ = batch
    model(sample, timestep, cond).sum().backward()
    for hook in hooks:
        hook.remove()
    model.zero_grad(set_to_none=True)
    return seen


def check_paths(base: nn.Module, batch, device: torch.device, top: int, rounds: int = 7):
    """Time every path of every distinct layer shape in isolation against the rule's choice."""
    model = dp.modulate(copy.deepcopy(base).to(device))
    inputs = layer_inputs(model, batch)
    cols = ("plain", *paths.PATHS)
    lines = [
        f"| layer (count) | matrix | input | r | ms: {' / '.join(cols)} | rule | fastest |",
        "|---|---|---|---|---|---|---|",
    ]
    counts: dict = {}
    first: dict = {}
    for name, layer in dp.modulated_layers(model):
        key = (layer.spec, *inputs[name])
        counts[key] = counts.get(key, 0) + 1
        first.setdefault(key, (name, layer))
    agree = total = 0
    lost = best_total = rule_total = plain_total = 0.0
    for (spec, shape, needs_dx), (name, layer) in first.items():
        count = counts[(spec, shape, needs_dx)]
        x = torch.randn(shape, device=device, requires_grad=needs_dx)
        plain_layer = layer.to_plain()
        dy = torch.randn_like(plain_layer(x))
        for div in (2, 4, 8, 32):
            rank = top // div
            if rank >= layer.max_rank:
                continue
            allowed = list(paths.training_costs(spec, rank, shape, needs_dx))
            modules: dict[str, nn.Module] = {"plain": plain_layer}
            for path in allowed:
                trial = copy.deepcopy(layer)
                trial.set_rank(rank)
                trial.path = path
                modules[path] = trial

            def run(module: nn.Module, x=x, dy=dy) -> Callable[[], None]:
                def once() -> None:
                    x.grad = None
                    for p in module.parameters():
                        p.grad = None
                    module(x).backward(dy)

                return once

            measured = bt.round_robin({k: run(v) for k, v in modules.items()}, device, rounds)
            chosen = paths.choose(spec, rank, shape, needs_dx)
            fastest = min(allowed, key=lambda p: measured[p])
            total += count
            agree += count * (chosen == fastest)
            lost += count * (measured[chosen] - measured[fastest])
            rule_total += count * measured[chosen]
            best_total += count * measured[fastest]
            plain_total += count * measured["plain"]
            fmt = " / ".join(f"{measured[c] * 1e3:.2f}" if c in measured else "-" for c in cols)
            m, n = spec.matrix_shape
            lines.append(
                f"| {name} ({count}) | {m}x{n} | {shape} | {rank} | {fmt} | {chosen} | {fastest} |"
            )
    lines += [
        "",
        f"the rule picked the measured-fastest path in {agree} of {total} layer-rank cases "
        f"(layers counted as often as they occur); its other picks cost {lost * 1e3:.1f} ms in "
        f"total, {lost / max(rule_total, 1e-12):.1%} of the factored layers' time on its picks "
        f"(all ranks above summed: rule {rule_total * 1e3:.1f} ms, fastest "
        f"{best_total * 1e3:.1f} ms, plain layers {plain_total * 1e3:.1f} ms)",
    ]
    return lines


def main(args: Args) -> dict:
    if args.preset not in PRESETS:
        raise SystemExit(f"unknown preset {args.preset!r}; choose from {sorted(PRESETS)}")
    started = time.perf_counter()
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    preset = dict(PRESETS[args.preset])
    if args.batch is not None:
        preset["batch"] = args.batch
    torch.manual_seed(args.seed)
    base = ConditionalUnet1D(ACTION_DIM, COND_DIM, preset["down_dims"])
    batch = make_batch(preset, device, args.seed)
    if args.paths_only:
        top = dp.max_rank(dp.modulate(copy.deepcopy(base)))
        text = "\n".join(check_paths(base, batch, device, top))
        print(text)
        return {"text": text}
    plain, configs, top = build_configs(base, device)
    for config in [plain, *configs]:
        for _ in range(args.warmup):
            train_step(config, batch, device)
    clock = bt.clock_for(device)
    timing = bt.interleaved(
        lambda: train_step(plain, batch, device),
        {c.name: (lambda c=c: train_step(c, batch, device)) for c in configs},
        args.rounds,
        clock,
    )
    memory = {c.name: tensor_accounting(c, batch) for c in [plain, *configs]}
    results = {
        "timing": timing,
        "memory": memory,
        "r_max": top,
        "clock": "thread CPU time" if clock else "wall clock",
    }
    if args.inference:
        low = next(c for c in configs if c.rank == top // 8)
        full = next(c for c in configs if c.rank == top)
        demod = dp.demodulate(copy.deepcopy(low.model))
        for model in (plain.model, low.model, full.model, demod):
            model.eval()
            forward_step(model, batch, device)
        results["inference"] = bt.interleaved(
            lambda: forward_step(plain.model, batch, device),
            {
                f"modulated {full.name}": lambda: forward_step(full.model, batch, device),
                f"modulated {low.name}": lambda: forward_step(low.model, batch, device),
                "demodulated (from r_max/8)": lambda: forward_step(demod, batch, device),
            },
            args.rounds,
            clock,
        )
    lines = report(args, preset, results, device)
    if args.check_paths:
        lines += ["", "### Compute paths against isolated layer timings", ""]
        lines += check_paths(base, batch, device, top)
    results["text"] = bt.finish([*lines, ""], started, args.markdown)
    return results


def report(args: Args, preset: dict, results: dict, device: torch.device) -> list[str]:
    timing, memory = results["timing"], results["memory"]
    plain_mem = memory["plain"]
    threads = torch.get_num_threads() if device.type == "cpu" else "n/a"
    cuda = device.type == "cuda"
    lines = [
        f"## rank_step: preset {args.preset} (down_dims {preset['down_dims']}, "
        f"batch {preset['batch']}, horizon {preset['horizon']}), r_max = {results['r_max']}",
        "",
        f"device {device.type} ({bt.machine(device)}), torch {torch.__version__}, {threads} "
        f"thread(s), {args.rounds} rounds, timed by {results['clock']}; plain step "
        f"{timing['plain']['median_s'] * 1e3:.0f} ms (median)",
        "",
        "| configuration | step ms | ratio to plain (median) | 25-75% | other clock | "
        "best / best | trainable | optimizer-state numbers | grad+Adam memory | "
        "saved activations |" + (" CUDA step peak |" if cuda else ""),
        "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if cuda else ""),
    ]
    for name, t in timing.items():
        mem = memory[name]
        lines.append(
            f"| {name} | {t['median_s'] * 1e3:.0f} | {t['ratio']:.3f} | {bt.spread(t)} | "
            f"{t['ratio_other']:.3f} | {t['best_ratio']:.3f} | {mem['trainable']:,} | "
            f"{mem['optimizer_state_numbers']:,} | "
            f"{mem['grad_state_bytes'] / plain_mem['grad_state_bytes']:.3f} | "
            f"{mem['activation_bytes'] / plain_mem['activation_bytes']:.3f} |"
            + (f" {mem['cuda_peak_bytes'] / plain_mem['cuda_peak_bytes']:.3f} |" if cuda else "")
        )
    if "inference" in results:
        lines += [
            "",
            "| inference (forward only, no grad) | ms | ratio to plain (median) | 25-75% | "
            "other clock | best / best |",
            "|---|---|---|---|---|---|",
        ]
        for name, t in results["inference"].items():
            lines.append(
                f"| {name} | {t['median_s'] * 1e3:.1f} | {t['ratio']:.3f} | {bt.spread(t)} | "
                f"{t['ratio_other']:.3f} | {t['best_ratio']:.3f} |"
            )
    return lines


def parse(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--preset", default=Args.preset, choices=sorted(PRESETS))
    parser.add_argument("--device", default=Args.device)
    parser.add_argument("--rounds", type=int, default=Args.rounds, help="interleaved rounds")
    parser.add_argument("--warmup", type=int, default=Args.warmup, help="untimed steps first")
    parser.add_argument("--threads", type=int, default=Args.threads, help="torch CPU threads")
    parser.add_argument("--batch", type=int, default=None, help="override the preset's batch")
    parser.add_argument("--no-inference", dest="inference", action="store_false",
                        help="skip the forward-only table")  # fmt: skip
    parser.add_argument("--check-paths", action="store_true",
                        help="also time every path of every layer shape")  # fmt: skip
    parser.add_argument("--paths-only", action="store_true", help="only the per-layer check")
    parser.add_argument("--markdown", default=None, help="also write the tables to this file")
    parser.add_argument("--seed", type=int, default=Args.seed)
    return Args(**vars(parser.parse_args(argv)))


if __name__ == "__main__":
    main(parse())
