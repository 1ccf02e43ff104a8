"""Training-step time and memory of a rank-modulated U-Net against the plain one, same run.

    python benchmarks/rank_step.py --preset cpu                 # 2-core CPU, a few minutes
    python benchmarks/rank_step.py --preset paper --device cuda # the paper's size, on a GPU
    python benchmarks/rank_step.py --preset cpu --check-cost-model

One process, one U-Net (drift_policy's ConditionalUnet1D), one batch, Adam everywhere. Every
configuration is its own copy of the same initial network:

- ``plain``: the network as built;
- ``floor (issue)``: plain, with every Conv1d weight's requires_grad off (biases trainable);
- ``floor (ours)``: modulated at full rank with every modulated weight frozen (our layer adds a
  trainable bias outside a frozen convolution, which PyTorch's CPU convolution does not);
- ``r_max``, ``r_max/2``, ``r_max/4``, ``r_max/8``, ``r_max/32``: modulated at that rank, the
  cost model choosing each layer's computation.

A training step is zero_grad, forward, MSE loss, backward, Adam step. Steps are interleaved
``plain, A, plain, B, plain, ...`` in rounds, and each configuration's ratio in a round is its
time over the mean of the plain steps right before and after it; the table quotes the median
over rounds (and the spread: the 25th-75th percentile). On a CPU with one thread the clock is
the thread's CPU time (the wall-clock ratio is printed beside it), elsewhere wall-clock time.
``plain (a second copy)`` is an A/A control that shows the measurement's noise. Memory is
tensor accounting (exact, the same on any device): gradients plus optimizer state, and the
activations saved for backward; on CUDA also ``torch.cuda.max_memory_allocated`` over a
step. The cost model's prediction is the measured plain step plus, for each modulated layer,
the model's estimate for its chosen path minus its estimate for the plain layer.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

import drift_policy as dp
from drift_policy.diffusion.unet import ConditionalUnet1D
from drift_policy.modulation.cost_model import default_cost_model
from drift_policy.modulation.paths import PATHS

ACTION_DIM = 10  # the MVS look-at action space
COND_DIM = 2 * ACTION_DIM  # two frames of proprioception
PRESETS = {
    "cpu": {"down_dims": (256, 512, 1024), "batch": 64, "horizon": 16},
    "paper": {"down_dims": (512, 1024, 2048), "batch": 256, "horizon": 16},
    "tiny": {"down_dims": (32, 64, 128), "batch": 8, "horizon": 16},  # for tests
}
RANK_DIVISORS = (1, 2, 4, 8, 32)


@dataclasses.dataclass
class Args:
    preset: str = "cpu"
    device: str = "cpu"
    rounds: int = 9
    warmup: int = 1
    threads: int = 1
    inference: bool = True
    check_cost_model: bool = False
    cost_model_only: bool = False
    markdown: str | None = None
    seed: int = 0


@dataclasses.dataclass
class Config:
    name: str
    model: nn.Module
    optimizer: torch.optim.Optimizer
    rank: int | None = None


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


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


def _timed(run: Callable[[], None], device: torch.device) -> tuple[float, float]:
    """(wall-clock seconds, CPU seconds of this thread) of one call."""
    _sync(device)
    wall, cpu = time.perf_counter(), time.thread_time()
    run()
    _sync(device)
    return time.perf_counter() - wall, time.thread_time() - cpu


def train_step(
    config: Config, batch: tuple[torch.Tensor, ...], device: torch.device
) -> tuple[float, float]:
    sample, timestep, cond, target = batch

    def step() -> None:
        config.optimizer.zero_grad(set_to_none=True)
        loss = nn.functional.mse_loss(config.model(sample, timestep, cond), target)
        loss.backward()
        config.optimizer.step()

    elapsed = _timed(step, device)
    config.optimizer.zero_grad(set_to_none=True)  # free the gradients between timed steps
    return elapsed


def forward_step(
    model: nn.Module, batch: tuple[torch.Tensor, ...], device: torch.device
) -> tuple[float, float]:
    sample, timestep, cond, _ = batch

    def forward() -> None:
        with torch.no_grad():
            model(sample, timestep, cond)

    return _timed(forward, device)


def _stats(values: list[float]) -> dict[str, float]:
    q = statistics.quantiles(values, n=4) if len(values) > 1 else [values[0]] * 3
    return {"ratio": statistics.median(values), "q25": q[0], "q75": q[2]}


def interleaved(
    plain: Callable[[], tuple[float, float]],
    variants: dict[str, Callable[[], tuple[float, float]]],
    rounds: int,
    clock: int,
) -> dict[str, dict[str, float]]:
    """``plain, A, plain, B, ..., plain`` per round; each variant's ratio is its time over the
    mean of the plain steps right before and after it. ``clock`` 0 reads wall-clock time, 1
    this thread's CPU time; the other clock's median ratio is kept as ``ratio_other``, and
    ``best_ratio`` is the ratio of the fastest runs."""
    ratios: dict[str, list[tuple[float, float]]] = {k: [] for k in variants}
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in variants}
    plain_times: list[tuple[float, float]] = []
    for _ in range(rounds):
        before = plain()
        plain_times.append(before)
        for name, run in variants.items():
            t = run()
            after = plain()
            plain_times.append(after)
            ratios[name].append(tuple(t[c] / (0.5 * (before[c] + after[c])) for c in (0, 1)))
            times[name].append(t)
            before = after
    other = 1 - clock
    best_plain = min(t[clock] for t in plain_times)
    out = {
        "plain": {
            "median_s": statistics.median(t[clock] for t in plain_times),
            "ratio": 1.0, "q25": 1.0, "q75": 1.0, "ratio_other": 1.0, "best_ratio": 1.0,
        }
    }  # fmt: skip
    for name in variants:
        out[name] = {
            "median_s": statistics.median(t[clock] for t in times[name]),
            **_stats([r[clock] for r in ratios[name]]),
            "ratio_other": statistics.median(r[other] for r in ratios[name]),
            "best_ratio": min(t[clock] for t in times[name]) / best_plain,
        }
    return out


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


def predicted_delta(
    model: nn.Module, inputs: dict, device: torch.device, frozen: bool = False
) -> float:
    """Sum over modulated layers of the cost model's (chosen path - plain layer) estimate."""
    cost = default_cost_model(device.type)
    delta = 0.0
    for name, layer in dp.modulated_layers(model):
        shape, needs_dx = inputs[name]
        plain = cost.estimate(layer.spec, layer.max_rank, shape, "dense", needs_dx)
        if frozen:
            path = "frozen"
        elif layer.is_dense:
            path = "dense"
        else:
            dummy = torch.empty(shape, device=device).requires_grad_(needs_dx)
            path = layer.choose_path(dummy)
        delta += cost.estimate(layer.spec, layer.current_rank, shape, path, needs_dx) - plain
    return delta


def _time_interleaved(
    runs: dict[str, Callable[[], None]], device: torch.device, rounds: int
) -> dict[str, float]:
    """Median seconds of each callable, timed round-robin so that drift hits all alike."""
    for run in runs.values():
        run()
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(rounds):
        for name, run in runs.items():
            _sync(device)
            start = time.perf_counter()
            run()
            _sync(device)
            times[name].append(time.perf_counter() - start)
    return {k: statistics.median(v) for k, v in times.items()}


def check_cost_model(
    base: nn.Module, batch, device: torch.device, top: int, rounds: int = 7
) -> list[str]:
    """Time every path of every distinct layer shape in isolation against the cost model."""
    cost = default_cost_model(device.type)
    model = dp.modulate(copy.deepcopy(base).to(device))
    inputs = layer_inputs(model, batch)
    cols = ("plain", *PATHS)
    lines = [
        f"| layer | matrix | input | r | measured ms: {' / '.join(cols)} | predicted ms "
        "| chosen | fastest |",
        "|---|---|---|---|---|---|---|---|",
    ]
    agree = total = 0
    lost = 0.0
    done = set()
    for name, layer in dp.modulated_layers(model):
        shape, needs_dx = inputs[name]
        key = (layer.spec, shape, needs_dx)
        if key in done:
            continue
        done.add(key)
        x = torch.randn(shape, device=device, requires_grad=needs_dx)
        plain_layer = layer.to_plain()
        dy = torch.randn_like(plain_layer(x))
        for div in (2, 4, 8, 32):
            rank = top // div
            if rank >= layer.max_rank:
                continue
            allowed = ["reference"]
            if layer.spec.factorisable:
                allowed += ["split", "merged"] + (
                    ["split_gemm"] if layer.spec.kind == "conv1d" else []
                )
            modules = {"plain": plain_layer}
            for path in allowed:
                trial = copy.deepcopy(layer)
                trial.set_rank(rank)
                trial.path = path
                modules[path] = trial

            def run(module: nn.Module, x=x, dy=dy) -> Callable[[], None]:
                def once() -> None:
                    x.grad = None
                    module(x).backward(dy)

                return once

            measured = _time_interleaved({k: run(v) for k, v in modules.items()}, device, rounds)
            probe = copy.deepcopy(layer)
            probe.set_rank(rank)
            chosen = probe.choose_path(x)
            fastest = min(allowed, key=lambda p: measured[p])
            predicted = {
                "plain": cost.estimate(layer.spec, layer.max_rank, shape, "dense", needs_dx)
            }
            for path in allowed:
                predicted[path] = cost.estimate(layer.spec, rank, shape, path, needs_dx)
            total += 1
            agree += chosen == fastest
            lost += measured[chosen] - measured[fastest]
            fmt = " / ".join(f"{measured[c] * 1e3:.1f}" if c in measured else "-" for c in cols)
            pfmt = " / ".join(f"{predicted[c] * 1e3:.1f}" if c in predicted else "-" for c in cols)
            m, n = layer.matrix_shape
            lines.append(
                f"| {name} | {m}x{n} | {shape} | {rank} | {fmt} | {pfmt} | {chosen} | {fastest} |"
            )
    lines.append("")
    lines.append(
        f"cost model picked the measured-fastest path in {agree} of {total} layer-rank cases; "
        f"its other picks cost {lost * 1e3:.1f} ms more in total (per step, summed over the "
        "distinct layer shapes above)"
    )
    return lines


def main(args: Args) -> dict:
    if args.preset not in PRESETS:
        raise SystemExit(f"unknown preset {args.preset!r}; choose from {sorted(PRESETS)}")
    started = time.perf_counter()
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    preset = PRESETS[args.preset]
    torch.manual_seed(args.seed)
    base = ConditionalUnet1D(ACTION_DIM, COND_DIM, preset["down_dims"])
    batch = make_batch(preset, device, args.seed)
    if args.cost_model_only:
        top = dp.max_rank(dp.modulate(copy.deepcopy(base)))
        text = "\n".join(check_cost_model(base, batch, device, top))
        print(text)
        return {"text": text}
    plain, configs, top = build_configs(base, device)
    for config in [plain, *configs]:
        for _ in range(args.warmup):
            train_step(config, batch, device)
    clock = 1 if device.type == "cpu" and torch.get_num_threads() == 1 else 0
    timing = interleaved(
        lambda: train_step(plain, batch, device),
        {c.name: (lambda c=c: train_step(c, batch, device)) for c in configs},
        args.rounds,
        clock,
    )
    memory = {c.name: tensor_accounting(c, batch) for c in [plain, *configs]}
    inputs = layer_inputs(configs[-1].model, batch)
    t_plain = timing["plain"]["median_s"]
    predicted = {"plain": 1.0, "plain (a second copy)": 1.0, "floor (issue)": None}
    for c in configs[2:]:
        frozen = c.name == "floor (ours)"
        predicted[c.name] = 1.0 + predicted_delta(c.model, inputs, device, frozen) / t_plain
    results = {
        "timing": timing,
        "memory": memory,
        "predicted": predicted,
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
        results["inference"] = interleaved(
            lambda: forward_step(plain.model, batch, device),
            {
                f"modulated {full.name}": lambda: forward_step(full.model, batch, device),
                f"modulated {low.name}": lambda: forward_step(low.model, batch, device),
                "demodulated (from r_max/8)": lambda: forward_step(demod, batch, device),
            },
            args.rounds,
            clock,
        )
    lines = report(args, results, device)
    if args.check_cost_model:
        lines += ["", "### Cost model against isolated layer timings", ""]
        lines += check_cost_model(base, batch, device, top)
    load = " / ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    lines += [
        "",
        f"benchmark wall time {time.perf_counter() - started:.0f} s; "
        f"load average at the end (1 / 5 / 15 min): {load}",
    ]
    text = "\n".join(lines)
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text + "\n")
    results["text"] = text
    return results


def _cpu_name() -> str:
    """The CPU model and logical core count (Linux /proc/cpuinfo), else the platform's name."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    names = [
        line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")
    ]
    if not names:
        return platform.processor() or platform.machine()
    return f"{names[0]}, {len(names)} logical cores"


def spread(t: dict[str, float]) -> str:
    return f"{t['q25']:.2f}-{t['q75']:.2f}"


def report(args: Args, results: dict, device: torch.device) -> list[str]:
    preset = PRESETS[args.preset]
    timing, memory, predicted = results["timing"], results["memory"], results["predicted"]
    plain_mem = memory["plain"]
    threads = torch.get_num_threads() if device.type == "cpu" else "n/a"
    machine = _cpu_name()
    if device.type == "cuda":
        machine = torch.cuda.get_device_name(device)
    lines = [
        f"## rank_step: preset {args.preset} (down_dims {preset['down_dims']}, "
        f"batch {preset['batch']}, horizon {preset['horizon']}), r_max = {results['r_max']}",
        "",
        f"device {device.type} ({machine}), torch {torch.__version__}, {threads} thread(s), "
        f"{args.rounds} rounds, timed by {results['clock']}; plain step "
        f"{timing['plain']['median_s'] * 1e3:.0f} ms (median)",
        "",
        "| configuration | step ms | ratio to plain (median) | 25-75% | other clock | "
        "best / best | predicted | trainable | optimizer-state numbers | grad+Adam memory | "
        "saved activations |" + (" CUDA step peak |" if device.type == "cuda" else ""),
        "|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if device.type == "cuda" else ""),
    ]
    for name, t in timing.items():
        mem = memory[name]
        pred = predicted.get(name)
        state_numbers = mem["optimizer_state_numbers"]
        lines.append(
            f"| {name} | {t['median_s'] * 1e3:.0f} | {t['ratio']:.3f} | {spread(t)} | "
            f"{t['ratio_other']:.3f} | {t['best_ratio']:.3f} | "
            f"{'-' if pred is None else f'{pred:.3f}'} | {mem['trainable']:,} | "
            f"{state_numbers:,} | "
            f"{mem['grad_state_bytes'] / plain_mem['grad_state_bytes']:.3f} | "
            f"{mem['activation_bytes'] / plain_mem['activation_bytes']:.3f} |"
            + (
                f" {mem['cuda_peak_bytes'] / plain_mem['cuda_peak_bytes']:.3f} |"
                if device.type == "cuda"
                else ""
            )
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
                f"| {name} | {t['median_s'] * 1e3:.1f} | {t['ratio']:.3f} | {spread(t)} | "
                f"{t['ratio_other']:.3f} | {t['best_ratio']:.3f} |"
            )
    return lines


def parse(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--rounds", type=int, default=Args.rounds)
    parser.add_argument("--warmup", type=int, default=Args.warmup)
    parser.add_argument("--threads", type=int, default=Args.threads)
    parser.add_argument("--no-inference", dest="inference", action="store_false")
    parser.add_argument("--check-cost-model", action="store_true")
    parser.add_argument(
        "--cost-model-only", action="store_true", help="only the per-layer cost-model check"
    )
    parser.add_argument("--markdown", default=None, help="also write the tables to this file")
    parser.add_argument("--seed", type=int, default=0)
    return Args(**vars(parser.parse_args(argv)))


if __name__ == "__main__":
    main(parse())
