"""The drift_policy benchmarks run end to end; their accounting is exact (tiny sizes)."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load(name: str):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_rank_step_accounting(tmp_path):
    bench = _load("rank_step")
    out = tmp_path / "table.md"
    res = bench.main(bench.Args(preset="unet-16", rounds=1, warmup=0, markdown=str(out)))
    memory, timing = res["memory"], res["timing"]
    assert res["r_max"] == 64
    assert set(timing) == {"plain", "plain (a second copy)", "floor (issue)", "floor (ours)"} | {
        f"{label} = {64 // d}"
        for label, d in (("r_max", 1), ("r_max/2", 2), ("r_max/4", 4), ("r_max/8", 8),
                         ("r_max/32", 32))
    }  # fmt: skip
    plain = memory["plain"]
    for name, mem in memory.items():
        # Adam keeps two moments per trainable number; the gradients are one more.
        assert mem["optimizer_state_numbers"] == 2 * mem["trainable"], name
        assert mem["gradient_numbers"] == mem["trainable"], name
        assert mem["grad_state_bytes"] == 4 * 3 * mem["trainable"], name
        assert timing[name]["ratio"] > 0
    assert memory["r_max = 64"]["trainable"] == plain["trainable"]
    assert memory["floor (issue)"]["trainable"] == memory["floor (ours)"]["trainable"]
    assert (
        memory["r_max/8 = 8"]["trainable"] < memory["r_max/2 = 32"]["trainable"]
        < plain["trainable"]
    )  # fmt: skip
    assert "| r_max/8 = 8 |" in out.read_text()
    assert set(res["inference"]) == {
        "plain", "modulated r_max = 64", "modulated r_max/8 = 8", "demodulated (from r_max/8)"
    }  # fmt: skip


def test_check_paths_compares_the_rule_with_the_fastest_path():
    bench = _load("rank_step")
    res = bench.main(bench.Args(preset="unet-16", paths_only=True))
    text = res["text"]
    assert "the rule picked the measured-fastest path in" in text
    rows = [line.split("|") for line in text.splitlines() if line.startswith("| ")]
    rows = [cells for cells in rows if re.fullmatch(r"\d+x\d+", cells[2].strip())]  # layer rows
    assert len(rows) >= 10
    for cells in rows:
        assert cells[-3].strip() in ("reference", "recompose", "factored"), cells  # the rule
        assert cells[-2].strip() in ("reference", "recompose", "factored"), cells  # the fastest


def test_policy_step_goals_and_inference(tmp_path):
    bench = _load("policy_step")
    args = bench.Args(
        preset=("unet-16",),
        rounds=1,
        divisors=(1, 8),
        policies=("uniform", "relative"),
        horizon=32,
        markdown=str(tmp_path / "t"),
    )
    res = bench.main(args)
    result = res["unet-16"]
    assert result["r_max"] == 64
    assert set(result["timing"]) == {
        "plain", "plain (a second copy)", "r = 64", "r = 8", "relative 8/64"
    }  # fmt: skip
    assert set(result["inference_1"]) == {
        "plain", "EMA of modulated r = 8", "EMA of modulated r = 64",
        "modulated policy itself, r = 8",
    }  # fmt: skip
    text = (tmp_path / "t").read_text()
    assert "| r = 8 | r_max/8 |" in text and "horizon 32" in text
    assert "| relative 8/64 | r_max/8 of each layer's own |" in text


def test_policy_step_phases_cover_the_step():
    import math

    bench = _load("policy_step")
    args = bench.Args(preset=("unet-16",), rounds=2, divisors=(1, 8), phases=True)
    res = bench.main(args)
    result = res["unet-16"]
    assert set(result["medians_s"]) == {"plain", "r = 64", "r = 8"}
    for name, phases in result["medians_s"].items():
        assert len(phases) == len(bench.PHASES) == 6, name
        assert all(math.isfinite(t) and t > 0 for t in phases), (name, phases)
        # The U-Net's forward (timed by its hooks) is most of the loss's forward.
        assert phases[2] > phases[1], (name, phases)
    assert "| r = 8 | " in res["text"] and "| U-Net forward |" in res["text"]


def test_policy_step_multiply_adds_are_what_torch_counts():
    """The --macs table's counts equal torch's FlopCounterMode on the ops that really run:
    plain, and each rank on the paths the rule picks (so the rule's costs are the real ones)."""
    import copy

    import torch
    from torch.utils.flop_counter import FlopCounterMode

    import drift_policy as dp

    bench = _load("policy_step")
    base = bench.make_policy(bench.PRESETS["unet-16"], 0, torch.device("cpu"))
    batch = bench.make_batch(64, 0, torch.device("cpu"))

    def counted(policy) -> FlopCounterMode:  # the whole step's products and convolutions
        with FlopCounterMode(display=False) as counter:
            policy.compute_loss(batch, generator=torch.Generator().manual_seed(0)).backward()
        return counter

    plain_total = counted(copy.deepcopy(base)).get_total_flops() // 2
    # The plain layers alone: each Conv1d's forward and backward, counted on its own inputs.
    inputs = []

    def record(conv, args) -> None:
        inputs.append((conv, args[0].detach(), args[0].requires_grad))

    convs = [m for m in base.noise_net.modules() if type(m) is torch.nn.Conv1d]
    hooks = [conv.register_forward_pre_hook(record) for conv in convs]
    base.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    for hook in hooks:
        hook.remove()
    with FlopCounterMode(display=False) as counter:
        for conv, x, needs_dx in inputs:
            conv(x.clone().requires_grad_(needs_dx)).sum().backward()
    plain_convs = counter.get_total_flops() // 2
    seen = set()
    for rank in (64, 32, 8):
        policy = copy.deepcopy(base)
        dp.modulate(policy.noise_net, rank=rank)
        plain, modulated, calls = bench.layer_multiply_adds(policy, batch)
        assert calls == len(inputs) == 33
        assert plain == plain_convs
        # Everything but the modulated layers is the same in both steps.
        assert counted(policy).get_total_flops() // 2 - plain_total == modulated - plain, rank
        seen.add(modulated)
    assert len(seen) == 3  # the ranks differ in arithmetic
    # The relative policy's counts are torch's too, and below the uniform rank's.
    policy = copy.deepcopy(base)
    bench.modulate_at(policy.noise_net, 8, "relative")
    plain, relative, _ = bench.layer_multiply_adds(policy, batch)
    assert counted(policy).get_total_flops() // 2 - plain_total == relative - plain
    args = bench.Args(
        preset=("unet-16",), divisors=(1, 8), macs=True, policies=("uniform", "relative")
    )
    text = bench.main(args)["text"]
    assert "| uniform | r_max = 64 | 33 | 0.216 | 0.216 | 1.000 | 33 of 33 |" in text
    assert "| uniform | r_max/8 = 8 | 33 | 0.216 | 0.182 | 0.844 | 14 of 33 |" in text
    assert f"| relative | r_max/8 = 8 | 33 | 0.216 | {relative / 1e9:.3f} |" in text
    assert relative < 0.182e9


def test_set_rank_benchmark_keeps_the_energy():
    bench = _load("set_rank")
    res = bench.main(
        bench.Args(preset="unet-32", ranks=(128, 64, 20, 8), threads=1, energy=True,
                   epoch_share=False)
    )  # fmt: skip
    assert len(res["times"]) == 3 and all(t > 0 for t in res["times"])
    assert res["energies"] and min(res["energies"]) >= 0.999
    assert bench.schedule_ranks(2048)[0] == 2048 and bench.schedule_ranks(2048)[-1] == 256


@pytest.mark.slow
def test_gpu_check_runs_on_the_cpu():
    bench = _load("gpu_check")
    assert bench.main(["--device", "cpu", "--rounds", "1"]) == 0
