"""benchmarks/lerobot_step.py runs LeRobot's step for every variant and reports its ratios
(the figures themselves are the benchmark's, not a test's)."""

from __future__ import annotations

import re

import pytest

from tests.lerobot.lerobot_helpers import load_benchmark, require_lerobot

require_lerobot()

pytestmark = pytest.mark.lerobot


def test_the_benchmark_times_plain_and_both_rank_policies(tmp_path):
    bench = load_benchmark()
    report = bench.main(
        ["--down-dims", "16", "32", "64", "--horizon", "16", "--batch", "4", "--rounds", "1",
         "--divisors", "2", "--markdown", str(tmp_path / "report.md")]
    )  # fmt: skip
    assert "r_max 64" in report
    rows = {
        line.split("|")[1].strip(): line for line in report.splitlines() if line.startswith("| ")
    }
    assert any(name.startswith("uniform r_max/2 (") for name in rows)
    assert any(name.startswith("relative r_max/2 (") for name in rows)
    for name, line in rows.items():
        if name.startswith(("uniform", "relative", "plain (a second")):
            ratio = float(line.split("|")[3])
            assert 0.05 < ratio < 20, line
    assert (tmp_path / "report.md").read_text().strip() == report.strip()
    trainable = [int(m.replace(",", "")) for m in re.findall(r"\(([\d,]+) trainable\)", report)]
    assert trainable[0] > max(trainable[1:])  # plain trains more than either modulated copy


def test_the_multiply_adds_of_lerobots_step_are_what_torch_counts():
    """``--macs`` on LeRobot's own step: the modulated layers' counts differ from plain's by
    exactly what torch's FlopCounterMode sees over the whole step (so Conv1d and
    ConvTranspose1d are counted on the paths that really run), and the table reports them."""
    import copy

    import torch
    from torch.utils.flop_counter import FlopCounterMode

    import drift_policy as dp

    bench = load_benchmark()
    base = bench.make_policy((16, 32, 64), 16)
    batch = bench.batch_of(base, 4)

    def whole_step(policy) -> int:  # every product and convolution of forward and backward
        torch.manual_seed(0)  # LeRobot's loss draws its noise and timesteps from torch's RNG
        with FlopCounterMode(display=False) as counter:
            policy.forward(batch)[0].backward()
        return counter.get_total_flops() // 2

    plain_total = whole_step(copy.deepcopy(base))
    seen = {}
    for name, policy in bench.variants_of(base, ["uniform", "relative"], [1, 2, 8]):
        plain, modulated, calls = bench.lm.step_multiply_adds(
            policy.diffusion.unet, lambda policy=policy: policy.forward(batch)
        )
        kinds = {m.spec.kind for _, m in dp.modulated_layers(policy.diffusion.unet)}
        assert kinds == {"conv1d", "conv_transpose1d"}
        assert calls == len(list(dp.modulated_layers(policy.diffusion.unet)))
        assert whole_step(policy) - plain_total == modulated - plain, name
        seen[name.split(" (")[0]] = modulated / plain
    assert seen["uniform r_max/1"] == seen["relative r_max/1"] == 1.0
    assert seen["relative r_max/8"] < seen["uniform r_max/8"] < seen["uniform r_max/2"]
    report = bench.main(
        ["--macs", "--down-dims", "16", "32", "64", "--horizon", "16", "--batch", "4",
         "--divisors", "1", "8"]
    )  # fmt: skip
    assert f"| {seen['relative r_max/8']:.3f} |" in report
    assert "| 1.000 |" in report
