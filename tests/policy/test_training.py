"""Real training steps at reduced rank lower the loss and touch only the trainable part."""

from __future__ import annotations

import pytest
import torch
from policy_helpers import (
    ACTION_DIM,
    COND_DIM,
    HORIZON,
    diffusers_inputs,
    make_diffusers_unet,
    make_unet,
    optimize,
)

import drift_policy as dp
from drift_policy.modulation import set_compute_path
from drift_policy.modulation.paths import PATHS


def _denoising_batch(batch=16, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    clean = torch.sin(torch.linspace(0, 3, HORIZON)).repeat(batch, ACTION_DIM, 1).transpose(1, 2)
    noise = torch.randn(batch, HORIZON, ACTION_DIM, generator=g)
    cond = torch.randn(batch, COND_DIM, generator=g)
    t = torch.randint(0, 100, (batch,), generator=g)
    return (clean + noise).to(dtype), t, cond.to(dtype), noise.to(dtype)


@pytest.mark.parametrize("path", ["auto", *PATHS])
def test_adam_steps_lower_the_loss_at_reduced_rank(path):
    model = make_unet((32, 64, 128), dtype=torch.float32)
    dp.modulate(model, rank=16)
    set_compute_path(model, path)
    frozen = {
        n: layer.w_frozen.clone() for n, layer in dp.modulated_layers(model) if not layer.is_dense
    }
    assert len(frozen) >= 10
    sample, t, cond, noise = _denoising_batch()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = optimize(opt, lambda: (model(sample, t, cond) - noise).square().mean(), 12)
    assert losses[-1] < 0.7 * losses[0], losses
    for name, layer in dp.modulated_layers(model):
        if name in frozen:
            assert torch.equal(layer.w_frozen, frozen[name]), name


def test_training_through_a_schedule_and_the_scheduler_ends_at_r_min():
    model = make_unet((32, 64, 128), dtype=torch.float32)
    dp.modulate(model)
    sample, t, cond, noise = _denoising_batch()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    scheduler = dp.RankScheduler(model, dp.RankSchedule("cosine", 128, 8, 4), optimizer=opt)
    scheduler.start()
    first = None
    for _ in range(5):
        for _ in range(4):
            opt.zero_grad()
            loss = (model(sample, t, cond) - noise).square().mean()
            loss.backward()
            opt.step()
            first = loss.item() if first is None else first
        scheduler.step()
    assert max(r for r, _ in dp.ranks(model).values()) == 8
    final = (model(sample, t, cond) - noise).square().mean().item()
    assert final < 0.7 * first


def test_diffusers_unet_trains_at_reduced_rank():
    model = make_diffusers_unet(dtype=torch.float32)
    dp.modulate(model, rank=4)
    x, t = diffusers_inputs(dtype=torch.float32)
    target = torch.zeros_like(x)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = optimize(opt, lambda: (model(x, t).sample - target).square().mean(), 10)
    assert losses[-1] < 0.7 * losses[0], losses
