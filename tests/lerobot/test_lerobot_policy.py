"""DRIFT on LeRobot's DiffusionPolicy: its U-Net modulated, LeRobot's own loss and optimizer
preset across rank changes, and LeRobot's save_pretrained / from_pretrained round trip."""

from __future__ import annotations

import logging

import pytest

from tests.lerobot.lerobot_helpers import (
    random_batch,
    rel_err,
    require_lerobot,
    state_policy,
    unet_output,
)

require_lerobot()

import torch  # noqa: E402
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: E402
from torch import nn  # noqa: E402

import drift_policy as dp  # noqa: E402

pytestmark = pytest.mark.lerobot
CONVS = (nn.Conv1d, nn.ConvTranspose1d)


def _train(policy, optimizer, steps, seed=0):
    policy.train()
    losses = []
    for step in range(steps):
        loss, _ = policy.forward(random_batch(policy, seed=seed + step))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        losses.append(loss.item())
    return losses


def test_modulate_converts_every_conv_of_lerobots_unet_including_the_transposed_ones():
    policy = state_policy()
    unet = policy.diffusion.unet
    convs = [m for m in unet.modules() if isinstance(m, nn.Conv1d | nn.ConvTranspose1d)]
    transposed = sum(isinstance(m, nn.ConvTranspose1d) for m in convs)
    assert transposed >= 2  # LeRobot upsamples with ConvTranspose1d
    dp.modulate(unet, layers=CONVS)
    layers = dp.modulated_layers(unet)
    assert len(layers) == len(convs)
    assert not any(isinstance(m, nn.Conv1d | nn.ConvTranspose1d) for m in unet.modules())


def test_lerobots_step_trains_through_rank_changes_and_each_change_keeps_the_function():
    policy = state_policy()
    unet = policy.diffusion.unet
    dp.modulate(unet, layers=CONVS)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    r_max = dp.max_rank(unet)
    schedule = dp.RankSchedule("linear", r_max=r_max, r_min=r_max // 8, total_epochs=2)
    scheduler = dp.RankScheduler(unet, schedule, optimizer=optimizer)
    scheduler.start()
    full = dp.trainable_count(unet)
    ranks = []
    for _ in range(3):
        losses = _train(policy, optimizer, 2)
        assert all(torch.isfinite(torch.tensor(losses)))
        before = unet_output(policy)
        scheduler.step()
        assert rel_err(unet_output(policy), before) < 1e-5  # a re-split moves no weight
        ranks.append(scheduler.rank)
    assert ranks == [schedule.rank_at(1), r_max // 8, r_max // 8]
    assert all(rank == min(r_max // 8, top) for rank, top in dp.ranks(unet).values())
    assert dp.trainable_count(unet) < full / 2  # the FiLM Linear layers stay as they are
    # the optimizer holds the new factors: another step changes them
    factors = {n: p.detach().clone() for n, p in unet.named_parameters() if p.requires_grad}
    _train(policy, optimizer, 1, seed=10)
    changed = [
        n for n, p in unet.named_parameters() if p.requires_grad and not torch.equal(p, factors[n])
    ]
    assert len(changed) == len(factors)


@pytest.mark.parametrize("rank", [1, "r_max/8", None])
def test_save_pretrained_then_a_plain_from_pretrained_computes_the_trained_function(
    tmp_path, rank, caplog
):
    policy = state_policy()
    unet = policy.diffusion.unet
    dp.modulate(unet, layers=CONVS)
    if rank is not None:
        dp.set_rank(unet, dp.max_rank(unet) // 8 if rank == "r_max/8" else rank, optimizer=None)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    optimizer.param_groups[0]["lr"] = 1e-2  # move every part away from its initial value
    _train(policy, optimizer, 3)
    expected = unet_output(policy)
    policy.save_pretrained(tmp_path)

    with caplog.at_level(logging.WARNING):
        loaded = DiffusionPolicy.from_pretrained(tmp_path)
    assert "Missing key" not in caplog.text
    assert not any(isinstance(m, dp.RankModulated) for m in loaded.modules())
    assert rel_err(unet_output(loaded), expected) < 1e-5
    # the rest of the policy came back too
    own = {k: v for k, v in policy.state_dict().items() if not k.startswith("diffusion.unet.")}
    for key, value in loaded.state_dict().items():
        if key in own:
            assert torch.equal(value, own[key]), key
    # a fresh untrained policy computes something else: the comparison can fail
    assert rel_err(unet_output(state_policy(seed=1)), expected) > 0.1


def test_a_modulated_policy_resumes_its_exact_factors_from_save_pretrained(tmp_path):
    from safetensors.torch import load_file

    policy = state_policy()
    dp.modulate(policy.diffusion.unet, layers=CONVS, rank=5)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    _train(policy, optimizer, 2)
    policy.save_pretrained(tmp_path)

    fresh = state_policy(seed=3)
    dp.modulate(fresh.diffusion.unet, layers=CONVS, rank=9)
    result = fresh.load_state_dict(load_file(tmp_path / "model.safetensors"), strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert dp.ranks(fresh.diffusion.unet) == dp.ranks(policy.diffusion.unet)
    own = policy.state_dict()
    for key, value in fresh.state_dict().items():
        assert torch.equal(value, own[key]), key
