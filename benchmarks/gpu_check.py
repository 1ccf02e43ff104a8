"""For whoever has a GPU: drift_policy's CUDA tests and the paper-size rank step, in minutes.

    python benchmarks/gpu_check.py                  # on a machine with a CUDA GPU (< 8 min)
    python benchmarks/gpu_check.py --device cpu     # reduced sizes: the same code, on a CPU

1. The tests that exercise the device (``tests/policy/test_devices.py``: compute paths, fused
   and foreach Adam, ``.data`` writes, rank changes, plain checkpoints, inference_mode; and
   ``tests/policy/test_autocast.py``: float16 and bfloat16 autocast on every path), run by
   pytest in a subprocess. With ``--device cpu`` they run on the CPU
   (``DRIFT_TEST_DEVICE=cpu``).
2. ``benchmarks/rank_step.py`` at the paper's size (``unet-512``, batch 256): the training
   step at r_max ... r_max/32 against plain, memory included (``unet-32``, batch 64, with
   ``--device cpu``).
3. ``benchmarks/set_rank.py``-style rank changes of the same network on the device: the time
   of each change of the paper's schedule from r_max to r_max/8 (four of them on the CPU).
4. A smoke of ``examples/dagger.py --preset paper`` on the device (pixels, ResNet-18-GN, the
   (512, 1024, 2048) U-Net, batch 256): 3 demonstrations, one bootstrapping epoch, one online
   iteration, 2 evaluation episodes, in a temporary folder (with ``--device cpu``: the
   ``smoke`` preset with pixel observations). Needs the ``vision`` extra on a GPU.

Everything prints as it goes; a summary at the end says what passed and how long it took.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
import rank_step  # noqa: E402
import set_rank  # noqa: E402

import drift_policy as dp  # noqa: E402
from drift_policy.diffusion.unet import ConditionalUnet1D  # noqa: E402

TESTS = ["tests/policy/test_devices.py", "tests/policy/test_autocast.py"]


def run_tests(device: str) -> bool:
    env = dict(os.environ)
    if device == "cpu":
        env["DRIFT_TEST_DEVICE"] = "cpu"
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *TESTS]
    print("$", " ".join(command), flush=True)
    return subprocess.run(command, cwd=ROOT, env=env).returncode == 0


def paper_smoke(device: str) -> bool:
    """One epoch and one iteration of the paper preset (the smoke preset on a CPU)."""
    preset = ["--preset", "paper", "--demos", "3"] if device == "cuda" else ["--preset", "smoke"]
    with tempfile.TemporaryDirectory() as out:
        command = [
            sys.executable, str(ROOT / "examples" / "dagger.py"), "--algo", "drift-dagger",
            *preset, "--obs", "pixels_agent_pos", "--device", device, "--offline-epochs", "1",
            "--online-iterations", "1", "--eval-episodes", "2", "--videos", "0", "--no-plots",
            "--no-progress", "--out", out,
        ]  # fmt: skip
        print("$", " ".join(command), flush=True)
        return subprocess.run(command, cwd=ROOT).returncode == 0


def rank_changes(device: torch.device, dims: tuple[int, ...], ranks: list[int]) -> list[str]:
    torch.manual_seed(0)
    model = dp.modulate(ConditionalUnet1D(10, 20, dims)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    batch = (
        torch.randn(8, 16, 10, device=device),
        torch.randint(0, 100, (8,), device=device),
        torch.randn(8, 20, device=device),
    )
    with torch.no_grad():
        y0 = model(*batch)
    lines = ["| rank change | seconds | output change (relative) |", "|---|---|---|"]
    previous = dp.max_rank(model)
    for rank in ranks:
        start = time.perf_counter()
        dp.set_rank(model, rank, optimizer=opt)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        seconds = time.perf_counter() - start
        with torch.no_grad():
            y = model(*batch)
        change = float((y - y0).abs().max() / y0.abs().max())
        lines.append(f"| {previous} -> {rank} | {seconds:.2f} | {change:.1e} |")
        previous = rank
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda", help="cuda (default) or cpu")
    parser.add_argument("--rounds", type=int, default=3, help="rank_step rounds")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("no CUDA device visible; run with --device cpu for the reduced check")
        return 2
    started = time.perf_counter()
    report = []
    ok = run_tests(device.type)
    report.append(f"tests ({', '.join(TESTS)}): {'passed' if ok else 'FAILED'}")
    preset = "unet-512" if device.type == "cuda" else "unet-32"
    result = rank_step.main(
        rank_step.Args(preset=preset, device=args.device, rounds=args.rounds, warmup=2)
    )
    timing = result["timing"]
    ratios = ", ".join(f"{k}: {v['ratio']:.3f}" for k, v in timing.items() if k != "plain")
    report.append(f"rank_step {preset}: plain step {timing['plain']['median_s'] * 1e3:.1f} ms; "
                  f"{ratios}")  # fmt: skip
    dims = rank_step.PRESETS[preset]["down_dims"]
    top = max(dims)
    ranks = set_rank.schedule_ranks(top)[1:]
    if device.type == "cpu":
        ranks = ranks[:: max(1, len(ranks) // 4)][:4]
    lines = rank_changes(device, dims, ranks)
    print("\n".join(lines), flush=True)
    seconds = [float(line.split("|")[2]) for line in lines[2:]]
    report.append(
        f"set_rank {preset} on {device.type}: {len(seconds)} changes, longest "
        f"{max(seconds):.2f} s, total {sum(seconds):.1f} s"
    )
    smoke = paper_smoke(device.type)
    report.append(f"examples/dagger.py paper-preset smoke: {'passed' if smoke else 'FAILED'}")
    ok = ok and smoke
    report.append(f"gpu_check wall time {time.perf_counter() - started:.0f} s")
    print("\n## gpu_check summary\n" + "\n".join(f"- {line}" for line in report), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
