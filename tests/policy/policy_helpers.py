"""Shared builders for the drift_policy tests: small real networks and their inputs.

(A uniquely named module rather than conftest.py, so that ``from policy_helpers import ...``
cannot pick up another test folder's conftest.)"""

from __future__ import annotations

import io

import torch
from diffusers import UNet1DModel
from torch import nn

from drift_policy.diffusion.unet import ConditionalUnet1D

ACTION_DIM = 3
COND_DIM = 6
HORIZON = 8


def make_unet(down_dims=(16, 32, 64), dtype=torch.float64, seed=0) -> ConditionalUnet1D:
    torch.manual_seed(seed)
    return ConditionalUnet1D(
        ACTION_DIM, COND_DIM, down_dims, diffusion_step_embed_dim=16, kernel_size=5, n_groups=8
    ).to(dtype)


def unet_inputs(batch=4, dtype=torch.float64, seed=1):
    g = torch.Generator().manual_seed(seed)
    sample = torch.randn(batch, HORIZON, ACTION_DIM, generator=g, dtype=dtype)
    timestep = torch.randint(0, 100, (batch,), generator=g)
    cond = torch.randn(batch, COND_DIM, generator=g, dtype=dtype)
    return sample, timestep, cond


def make_diffusers_unet(dtype=torch.float64, seed=0) -> UNet1DModel:
    """diffusers' UNet1DModel from a config (no download): Conv1d ResConvBlocks, attention."""
    torch.manual_seed(seed)
    model = UNet1DModel(
        sample_size=64,
        in_channels=2,
        out_channels=2,
        extra_in_channels=32,
        block_out_channels=(16, 32, 32),
        norm_num_groups=8,
        time_embedding_type="fourier",
        flip_sin_to_cos=True,
        use_timestep_embedding=False,
    )
    return model.double() if dtype == torch.float64 else model


def diffusers_inputs(batch=2, dtype=torch.float64, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 2, 64, generator=g, dtype=dtype), torch.tensor([3, 70])[:batch]


def save_load(state: dict) -> dict:
    """``state`` through ``torch.save`` and ``torch.load(weights_only=True)``, in memory."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b|."""
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def conv_net(dtype=torch.float64, seed=0) -> nn.Sequential:
    """A small stack exercising every supported setting."""
    torch.manual_seed(seed)
    return nn.Sequential(
        nn.Conv1d(4, 24, 5, padding=2),
        nn.Mish(),
        nn.Conv1d(24, 24, 3, stride=2, padding=1, padding_mode="reflect"),
        nn.Mish(),
        nn.Conv1d(24, 16, 3, dilation=2, padding="same", padding_mode="circular"),
        nn.Conv1d(16, 16, 3, groups=4, padding=1, bias=False),
        nn.ConvTranspose1d(16, 12, 4, stride=2, padding=1),
        nn.Conv1d(12, 4, 1),
    ).to(dtype)


def optimize(optimizer: torch.optim.Optimizer, loss_fn, steps: int) -> list[float]:
    """``steps`` real optimizer steps on ``loss_fn()``; returns the losses."""
    losses = []
    for _ in range(steps):
        optimizer.zero_grad()
        loss = loss_fn()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return losses
