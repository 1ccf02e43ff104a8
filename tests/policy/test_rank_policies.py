"""Per-layer rank policies: the uniform, relative and energy rules, rank mappings in set_rank
and set_lora_rank, and the scheduler under each policy (outputs kept, energy kept, resume)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from policy_helpers import (
    diffusers_inputs,
    make_diffusers_unet,
    make_unet,
    rel_err,
    save_load,
    unet_inputs,
)

import drift_policy as dp
from drift_policy.rank_policies import energy_rank


def _spectrum_energy(matrix: torch.Tensor) -> torch.Tensor:
    return torch.linalg.svdvals(matrix.to(torch.float64)) ** 2


def test_energy_rank_against_the_svd_on_a_known_spectrum():
    g = torch.Generator().manual_seed(0)
    u, _ = torch.linalg.qr(torch.randn(12, 12, generator=g, dtype=torch.float64))
    v, _ = torch.linalg.qr(torch.randn(30, 12, generator=g, dtype=torch.float64))
    s = torch.tensor([8.0, 4.0, 2.0, 1.0] + [0.1] * 8, dtype=torch.float64)
    matrix = u @ torch.diag(s) @ v.t()
    energy = s**2 / (s**2).sum()  # 64, 16, 4, 1 and eight 0.01 of 85.08
    cumulative = torch.cumsum(energy, 0)
    for share in (0.5, 0.75, 0.9, 0.98, 0.999, 1.0):
        expected = int(torch.nonzero(cumulative >= share - 1e-12)[0]) + 1
        assert energy_rank(matrix, share) == expected
        assert energy_rank(matrix.t(), share) == expected  # a tall matrix alike
    assert energy_rank(matrix, 0.7) == 1 and energy_rank(matrix, 0.95) == 3
    assert energy_rank(matrix, 1.0) == 12
    assert energy_rank(torch.zeros(4, 9), 0.9) == 1


def test_relative_ranks_are_the_fraction_of_each_layers_own_full_rank():
    model = dp.modulate(make_unet())
    found = dp.ranks(model)
    ranks = dp.relative_ranks(model, 1 / 8)
    assert set(ranks) == set(found)
    for name, (_, top) in found.items():
        assert ranks[name] == max(1, math.ceil(top / 8))
    assert dp.relative_ranks(model, 1.0) == {n: top for n, (_, top) in found.items()}
    # Not the uniform rule: the narrow layers go down too.
    uniform = {n: min(dp.max_rank(model) // 8, top) for n, (_, top) in found.items()}
    assert ranks != uniform


@pytest.mark.parametrize("bad", [0, 1.5, -0.1, "1/8", True])
def test_relative_and_energy_refuse_bad_values(bad):
    model = dp.modulate(make_unet())
    with pytest.raises(dp.InvalidRankError, match="fraction"):
        dp.relative_ranks(model, bad)
    with pytest.raises(dp.InvalidRankError, match="share"):
        dp.energy_ranks(model, bad)


def test_set_rank_with_a_mapping_keeps_outputs_and_gives_each_layer_its_rank():
    model = make_unet()
    x = unet_inputs()
    with torch.no_grad():
        ref = model(*x)
    dp.modulate(model)
    for ranks in (dp.relative_ranks(model, 1 / 4), dp.energy_ranks(model, 0.8)):
        dp.set_rank(model, ranks, optimizer=None)
        assert {n: r for n, (r, _) in dp.ranks(model).items()} == ranks
        with torch.no_grad():
            assert rel_err(model(*x), ref) < 1e-10
    # Layers not named keep their rank.
    before = dp.ranks(model)
    first = next(iter(before))
    dp.set_rank(model, {first: 1}, optimizer=None)
    after = dp.ranks(model)
    assert after[first][0] == 1
    assert {n: v for n, v in after.items() if n != first} == {
        n: v for n, v in before.items() if n != first
    }


def test_set_rank_mapping_errors_name_the_layer_and_value():
    model = dp.modulate(make_unet())
    name, (_, top) = next(iter(dp.ranks(model).items()))
    with pytest.raises(dp.InvalidRankError, match="no adapted layer is named 'nope'"):
        dp.set_rank(model, {"nope": 2}, optimizer=None)
    with pytest.raises(dp.InvalidRankError, match=f"rank {top + 1} for layer '{name}'"):
        dp.set_rank(model, {name: top + 1}, optimizer=None)
    with pytest.raises(dp.InvalidRankError, match=f"layer '{name}'.*>= 1"):
        dp.set_rank(model, {name: 0}, optimizer=None)
    assert all(r == top for r, top in dp.ranks(model).values())  # nothing changed


def test_energy_ranks_keep_the_share_and_are_the_smallest_that_do():
    model = dp.modulate(make_unet())
    for share in (0.5, 0.9):
        ranks = dp.energy_ranks(model, share)
        dp.set_rank(model, ranks, optimizer=None)
        for name, layer in dp.modulated_layers(model):
            energy = _spectrum_energy(layer.effective_weight().detach().reshape(layer.matrix_shape))
            total = float(energy.sum())
            r = ranks[name]
            assert float(energy[:r].sum()) >= share * total * (1 - 1e-9)
            if r > 1:
                assert float(energy[: r - 1].sum()) < share * total
            if not layer.is_dense:  # the trainable part holds that energy
                trained = _spectrum_energy((layer.u * layer.s) @ layer.vh).detach()
                assert float(trained.sum()) >= 0.999 * float(energy[:r].sum())


@pytest.mark.parametrize("policy", ["relative", dp.EnergyRanks(0.7)])
def test_scheduler_under_a_policy_keeps_outputs_and_lowers_every_layer(policy):
    model = make_unet()
    x = unet_inputs()
    dp.modulate(model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    top = dp.max_rank(model)
    schedule = dp.RankSchedule("linear", r_max=top, r_min=top // 8, total_epochs=4)
    scheduler = dp.RankScheduler(model, schedule, optimizer=opt, policy=policy)
    assert scheduler.start() == top
    assert all(r == m for r, m in dp.ranks(model).values())
    previous = dp.ranks(model)
    for _ in range(4):
        with torch.no_grad():
            ref = model(*x)
        rank = scheduler.step()
        with torch.no_grad():
            assert rel_err(model(*x), ref) < 1e-10
        now = {n: r for n, (r, _) in dp.ranks(model).items()}
        if policy == "relative":
            assert now == dp.relative_ranks(model, rank / top)
            assert all(now[n] <= previous[n][0] for n in now)
        else:  # the ranks of the weights as they were at the change
            assert now == dp.energy_ranks(model, policy.share_at(rank, top, top // 8))
        previous = dp.ranks(model)
        # A real training step at the new ranks.
        opt.zero_grad()
        model(*x).square().mean().backward()
        opt.step()
    final = {n: r for n, (r, _) in dp.ranks(model).items()}
    if policy == "relative":
        assert final == dp.relative_ranks(model, 1 / 8)
        narrow = [n for n, (_, m) in dp.ranks(model).items() if m <= top // 8]
        assert narrow and all(final[n] < dp.ranks(model)[n][1] for n in narrow)
    else:
        assert max(final.values()) < top


def test_energy_policy_share_follows_the_schedule():
    policy = dp.EnergyRanks(0.8)
    assert policy.share_at(128, 128, 16) == 1.0
    assert policy.share_at(16, 128, 16) == pytest.approx(0.8)
    assert policy.share_at(72, 128, 16) == pytest.approx(0.9)
    with pytest.raises(dp.ScheduleError, match="final_share"):
        dp.EnergyRanks(1.0)
    with pytest.raises(dp.ScheduleError, match="policy must be one of"):
        dp.RankScheduler(
            dp.modulate(make_unet()),
            dp.RankSchedule("linear", 8, 2, 4),
            optimizer=None,
            policy="adaptive",
        )


def test_scheduler_resume_under_a_policy_and_refusal_of_another():
    model = dp.modulate(make_unet())
    top = dp.max_rank(model)
    schedule = dp.RankSchedule("linear", r_max=top, r_min=top // 8, total_epochs=4)
    scheduler = dp.RankScheduler(model, schedule, optimizer=None, policy="relative")
    scheduler.start()
    scheduler.step()
    scheduler.step()
    saved_model = save_load(model.state_dict())
    saved = save_load(scheduler.state_dict())

    fresh = dp.modulate(make_unet(seed=5))
    fresh.load_state_dict(saved_model)
    assert dp.ranks(fresh) == dp.ranks(model)
    again = dp.RankScheduler(fresh, schedule, optimizer=None, policy="relative")
    again.load_state_dict(saved)
    again.step()
    scheduler.step()
    assert dp.ranks(fresh) == dp.ranks(model)
    other = dp.RankScheduler(fresh, schedule, optimizer=None, policy="uniform")
    with pytest.raises(dp.ScheduleError, match="rank policy"):
        other.load_state_dict(saved)


def test_diffusers_unet_under_relative_ranks():
    model = make_diffusers_unet()
    x, t = diffusers_inputs()
    with torch.no_grad():
        ref = model(x, t).sample
    dp.modulate(model, layers=(torch.nn.Conv1d, torch.nn.Linear))
    ranks = dp.relative_ranks(model, 1 / 4)
    dp.set_rank(model, ranks, optimizer=None)
    with torch.no_grad():
        assert rel_err(model(x, t).sample, ref) < 1e-10
    assert {n: r for n, (r, _) in dp.ranks(model).items()} == ranks


def test_lora_takes_per_layer_ranks():
    model = make_unet()
    x = unet_inputs()
    with torch.no_grad():
        ref = model(*x)
    probe = dp.modulate(copy.deepcopy(model))
    ranks = dp.relative_ranks(probe, 1 / 4)
    dp.inject_lora(model, ranks, optimizer=None)
    assert {n: layer.current_rank for n, layer in dp.lora_layers(model)} == ranks
    smaller = {n: max(1, r // 2) for n, r in ranks.items()}
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    dp.set_lora_rank(model, smaller, optimizer=opt)
    assert {n: layer.current_rank for n, layer in dp.lora_layers(model)} == smaller
    with torch.no_grad():
        assert rel_err(model(*x), ref) < 1e-10
    with pytest.raises(dp.InvalidRankError, match="names no rank"):
        dp.inject_lora(make_unet(), {next(iter(ranks)): 1})
