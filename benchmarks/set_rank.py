"""How long a rank change takes, and how much of the top spectral energy the new split keeps.

    python benchmarks/set_rank.py                                # unet-512, the paper's U-Net
    python benchmarks/set_rank.py --preset unet-256 --energy     # against exact SVDs too
    python benchmarks/set_rank.py --ranks 2048 1024 256 64       # explicit rank changes

The network is modulated at full rank and taken through the rank changes of the paper's
schedule (sigmoid from r_max to r_max / 8 over 100 bootstrapping epochs, tau 0.5, ranks within
32 of r_max held at r_max, as ``examples/dagger.py --preset paper`` schedules them), with real
Adam steps between changes (lr 1e-4, a small batch: the factors move away from the split, so
that the next one starts from trained factors as in a run). Each ``set_rank`` call is timed
(wall clock, with the optimizer rebound as the loop does). With ``--energy`` every factored
layer's kept energy ``||U diag(s) Vh||_F^2`` is compared against the exact top-r energy of its
effective weight (the eigenvalues of its Gram matrix in float64, untimed).

The rank change's share of training time is given against one training step of the DAgger
``paper`` preset's U-Net (unet-512, batch 256, state observations: the paper preset's ResNet-18
image encoder only adds to the step, so the share is an upper bound) times the batches of an
epoch (``--batches-per-epoch``: 100 demonstrations of about 126 steps, 256 per batch, gives
49), on the same threads as the rank changes.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

import drift_policy as dp
from drift_policy.diffusion.unet import ConditionalUnet1D

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_timing as bt
from policy_step import PRESETS as POLICY_PRESETS
from policy_step import build, make_batch, make_policy, step_fn

PRESETS = {
    "unet-32": (32, 64, 128),
    "unet-128": (128, 256, 512),
    "unet-256": (256, 512, 1024),
    "unet-512": (512, 1024, 2048),
}


@dataclasses.dataclass
class Args:
    preset: str = "unet-512"
    ranks: tuple[int, ...] | None = None  # None: the paper schedule's changes
    threads: int = 2
    steps: int = 1
    energy: bool = False
    epoch_share: bool = True
    batches_per_epoch: int = 49
    markdown: str | None = None
    seed: int = 0


def schedule_ranks(top: int) -> list[int]:
    """The distinct ranks of the paper's schedule, in order (the first is r_max)."""
    schedule = dp.RankSchedule(
        "sigmoid", r_max=top, r_min=top // 8, total_epochs=100, tau=0.5, full_rank_margin=32
    )
    ranks: list[int] = []
    for epoch in range(101):
        rank = schedule.rank_at(epoch)
        if not ranks or rank != ranks[-1]:
            ranks.append(rank)
    return ranks


def kept_energy(model: torch.nn.Module, before: dict[str, torch.Tensor]) -> list[float]:
    out = []
    for name, layer in dp.modulated_layers(model):
        if layer.is_dense:
            continue
        # The exact top-r energy: the r largest eigenvalues of the smaller Gram matrix, in
        # float64 (the same figure as squared singular values, minutes faster at 2048 x 10240).
        w = before[name]
        gram = w @ w.t() if w.shape[0] <= w.shape[1] else w.t() @ w
        exact = torch.linalg.eigvalsh(gram).flip(0)[: layer.current_rank].sum()
        u, s, vh = (t.detach().double() for t in (layer.u, layer.s, layer.vh))
        kept = ((u * s) @ vh).square().sum()
        out.append(float(kept / exact))
    return out


def paper_step_seconds(seed: int) -> float:
    """Median of three training steps of the DAgger paper preset's policy (unet-512, batch 256,
    the EMA included), on the current threads."""
    device = torch.device("cpu")
    base = make_policy(POLICY_PRESETS["unet-512"], seed, device)
    config = build(base, None, "fused", "plain", device)
    run = step_fn(config, make_batch(256, seed, device), device)
    run()
    return statistics.median(run()[0] for _ in range(3))


def main(args: Args) -> dict:
    started = time.perf_counter()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    dims = PRESETS[args.preset]
    model = dp.modulate(ConditionalUnet1D(10, 20, dims))
    top = dp.max_rank(model)
    ranks = list(args.ranks) if args.ranks else schedule_ranks(top)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(args.seed)
    batch = (
        torch.randn(8, 16, 10, generator=g),
        torch.randint(0, 100, (8,), generator=g),
        torch.randn(8, 20, generator=g),
    )
    rows, times, energies = [], [], []
    previous = dp.max_rank(model)
    for rank in ranks:
        for _ in range(args.steps):
            opt.zero_grad(set_to_none=True)
            model(*batch).square().mean().backward()
            opt.step()
        before = {}
        if args.energy:
            before = {
                n: layer.effective_weight().detach().reshape(layer.matrix_shape).double()
                for n, layer in dp.modulated_layers(model)
            }
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the optimizer is passed: nothing to warn about
            dp.set_rank(model, rank, optimizer=opt)
        seconds = time.perf_counter() - start
        energy = kept_energy(model, before) if args.energy else []
        if rank != previous:
            times.append(seconds)
        energies += energy
        rows.append(
            f"| {previous} -> {rank} | {seconds:.2f} | "
            + (f"{min(energy):.6f} / {statistics.mean(energy):.6f} |" if energy else "- |")
        )
        previous = rank
    lines = [
        f"## set_rank: {args.preset} U-Net {dims}, r_max = {top}, {args.threads} thread(s), "
        f"{args.steps} Adam step(s) between changes",
        "",
        f"machine {bt.machine(torch.device('cpu'))}, torch {torch.__version__}, load average "
        f"at the start {bt.load_average()}",
        "",
        "| rank change | seconds | kept / exact top-r energy (worst / mean layer) |",
        "|---|---|---|",
        *rows,
        "",
        f"{len(times)} rank changes: median {statistics.median(times):.2f} s, longest "
        f"{max(times):.2f} s, total {sum(times):.1f} s"
        + (f"; kept energy: worst layer {min(energies):.6f}" if energies else ""),
    ]
    results = {"times": times, "energies": energies, "ranks": ranks}
    if args.epoch_share:
        step = paper_step_seconds(args.seed)
        epoch = step * args.batches_per_epoch
        results["epoch_s"] = epoch
        lines.append(
            f"one training step of the DAgger paper preset's policy (unet-512, batch 256, "
            f"{args.threads} thread(s)): "
            f"{step:.2f} s, so an epoch of {args.batches_per_epoch} batches is {epoch:.0f} s; "
            f"the longest rank change above is {max(times) / epoch:.2%} of it, the median "
            f"{statistics.median(times) / epoch:.2%}"
        )
    results["text"] = bt.finish(lines, started, args.markdown)
    return results


def parse(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--preset", default=Args.preset, choices=sorted(PRESETS))
    parser.add_argument("--ranks", type=int, nargs="+", default=None,
                        help="rank changes to time (default: the paper schedule's)")  # fmt: skip
    parser.add_argument("--threads", type=int, default=Args.threads, help="torch CPU threads")
    parser.add_argument("--steps", type=int, default=Args.steps,
                        help="Adam steps between rank changes")  # fmt: skip
    parser.add_argument("--energy", action="store_true",
                        help="compare the kept energy against exact SVDs")  # fmt: skip
    parser.add_argument("--no-epoch-share", dest="epoch_share", action="store_false",
                        help="skip timing the paper preset's training step")  # fmt: skip
    parser.add_argument("--batches-per-epoch", type=int, default=Args.batches_per_epoch)
    parser.add_argument("--markdown", default=None, help="also write the table to this file")
    parser.add_argument("--seed", type=int, default=Args.seed)
    ns = parser.parse_args(argv)
    return Args(**{**vars(ns), "ranks": tuple(ns.ranks) if ns.ranks else None})


if __name__ == "__main__":
    main(parse())
