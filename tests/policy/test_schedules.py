"""Rank schedules follow the paper's formulas; the scheduler applies them to model and optimizer."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from policy_helpers import make_unet, unet_inputs

import drift_policy as dp
from drift_policy.schedules import RankSchedule, schedule_values


def _formula(decay, i, t, r_max, r_min, tau=None, mid=None):
    """The formulas of drift-method.md, written independently of the implementation."""
    if decay == "linear":
        value = r_max - (r_max - r_min) * i / t
    elif decay == "cosine":
        value = r_min + 0.5 * (r_max - r_min) * (1 + math.cos(math.pi * i / t))
    elif decay == "sigmoid":
        value = r_max - (r_max - r_min) / (
            1 + math.exp(-tau * (i - (t / 2 if mid is None else mid)))
        )
    else:
        value = r_min + (r_max - r_min) * math.exp(-tau * i)
    return min(max(math.floor(value), r_min), r_max)


@pytest.mark.parametrize(
    ("decay", "tau"),
    [
        ("linear", None),
        ("cosine", None),
        ("sigmoid", 0.5),
        ("sigmoid", 0.1),
        ("exponential", 0.1),
        ("exponential", 0.5),
    ],
)
@pytest.mark.parametrize(
    ("r_max", "r_min", "epochs"), [(2048, 256, 100), (1024, 128, 35), (64, 8, 7)]
)
def test_values_match_the_formulas(decay, tau, r_max, r_min, epochs):
    schedule = RankSchedule(decay, r_max, r_min, epochs, tau=tau)
    values = schedule_values(schedule)
    expected = [_formula(decay, i, epochs, r_max, r_min, tau) for i in range(epochs)] + [r_min]
    assert values == expected
    assert all(r_min <= v <= r_max for v in values)
    assert values[-1] == r_min
    assert all(a >= b for a, b in itertools.pairwise(values))  # non-increasing
    assert schedule.rank_at(epochs + 20) == r_min


def test_known_values():
    assert schedule_values(RankSchedule("linear", 100, 20, 4)) == [100, 80, 60, 40, 20]
    assert schedule_values(RankSchedule("cosine", 100, 20, 2)) == [100, 60, 20]
    sig = RankSchedule("sigmoid", 2048, 256, 100, tau=0.5)
    assert sig.rank_at(50) == 2048 - 896  # the midpoint: halfway
    assert sig.rank_at(0) == 2047  # floor(2048 - 2.5e-8): the formula's own floor
    assert RankSchedule("sigmoid", 2048, 256, 100, tau=0.5, full_rank_margin=1).rank_at(0) == 2048
    assert RankSchedule("sigmoid", 100, 20, 10, tau=1.0, midpoint=2).rank_at(2) == 60
    assert RankSchedule("exponential", 100, 20, 10, tau=0.5).rank_at(1) == math.floor(
        20 + 80 * math.exp(-0.5)
    )


@pytest.mark.parametrize(
    "kwargs",
    [
        {"decay": "step", "r_max": 8, "r_min": 2, "total_epochs": 3},
        {"decay": "linear", "r_max": 8, "r_min": 9, "total_epochs": 3},
        {"decay": "linear", "r_max": 8, "r_min": 0, "total_epochs": 3},
        {"decay": "linear", "r_max": 8, "r_min": 2, "total_epochs": 0},
        {"decay": "sigmoid", "r_max": 8, "r_min": 2, "total_epochs": 3},
        {"decay": "exponential", "r_max": 8, "r_min": 2, "total_epochs": 3, "tau": -1.0},
        {"decay": "linear", "r_max": 8, "r_min": 2, "total_epochs": 3, "tau": 0.5},
        {"decay": "cosine", "r_max": 8, "r_min": 2, "total_epochs": 3, "midpoint": 1.0},
        {"decay": "linear", "r_max": 8.0, "r_min": 2, "total_epochs": 3},
    ],
)
def test_bad_schedules(kwargs):
    with pytest.raises(dp.ScheduleError):
        RankSchedule(**kwargs)


def test_scheduler_sets_model_rank_and_keeps_optimizer_and_lr_scheduler():
    model = dp.modulate(make_unet())
    inputs = unet_inputs()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    lr_sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=50)
    schedule = RankSchedule("sigmoid", 64, 8, 6, tau=1.0)
    scheduler = dp.RankScheduler(model, schedule, optimizer=opt)
    assert scheduler.start() == schedule.rank_at(0) == 61
    assert max(r for r, _ in dp.ranks(model).values()) == 61
    seen = []
    for epoch in range(1, 9):
        for _ in range(2):
            opt.zero_grad()
            model(*inputs).square().mean().backward()
            opt.step()
            lr_sched.step()
        rank = scheduler.step()
        assert rank == schedule.rank_at(epoch)
        assert max(r for r, _ in dp.ranks(model).values()) == rank
        assert len(opt.param_groups) == 1
        assert [id(p) for p in opt.param_groups[0]["params"]] == [id(p) for p in model.parameters()]
        expected_lr = 1e-3 * (1 + math.cos(math.pi * 2 * epoch / 50)) / 2
        assert opt.param_groups[0]["lr"] == pytest.approx(expected_lr, rel=1e-9)
        seen.append(rank)
    assert seen[-1] == 8 and len(set(seen)) > 3
    resumed = dp.RankScheduler(dp.modulate(make_unet()), schedule)
    resumed.load_state_dict(scheduler.state_dict())
    assert resumed.epoch == 8 and resumed.rank == 8
    assert resumed.step() == 8  # loaded: no start() needed


def test_construction_leaves_model_and_optimizer_alone_until_start():
    model = dp.modulate(make_unet())
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    params = [id(p) for p in opt.param_groups[0]["params"]]
    schedule = RankSchedule("linear", 64, 8, 4)
    scheduler = dp.RankScheduler(model, RankSchedule("sigmoid", 64, 8, 6, tau=1.0), optimizer=opt)
    assert scheduler.rank == 61 and not scheduler.started
    assert model.state_dict().keys() == before.keys()
    assert all(torch.equal(model.state_dict()[k], v) for k, v in before.items())
    assert [id(p) for p in opt.param_groups[0]["params"]] == params
    with pytest.raises(dp.ScheduleError, match=r"call scheduler.start\(\)"):
        scheduler.step()
    assert scheduler.epoch == 0  # the refused step changed nothing
    # A resumed run: a second scheduler over a model whose state was loaded is not started.
    started = dp.RankScheduler(model, schedule, optimizer=opt)
    assert started.start() == 64 and started.step() == 50
    assert max(r for r, _ in dp.ranks(model).values()) == 50


def test_scheduler_rejects_r_max_above_the_model():
    model = dp.modulate(make_unet())
    with pytest.raises(dp.ScheduleError, match="above the model's largest layer rank 64"):
        dp.RankScheduler(model, RankSchedule("linear", 65, 8, 4))


def test_scheduler_with_lora_merges_and_reinjects():
    model = make_unet()
    dp.inject_lora(model, rank=32)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    scheduler = dp.RankScheduler(
        model, RankSchedule("linear", 32, 4, 2), optimizer=opt, method="lora"
    )
    assert scheduler.start() == 32
    inputs = unet_inputs()
    with torch.no_grad():
        y = model(*inputs)
    assert scheduler.step() == 18
    assert all(layer.current_rank == min(18, layer.max_rank) for _, layer in dp.lora_layers(model))
    assert any(layer.current_rank == 18 for _, layer in dp.lora_layers(model))
    with torch.no_grad():
        assert torch.allclose(model(*inputs), y, rtol=0, atol=1e-12)
    trainable = [p for p in model.parameters() if p.requires_grad]
    assert [id(p) for p in opt.param_groups[0]["params"]] == [id(p) for p in trainable]
