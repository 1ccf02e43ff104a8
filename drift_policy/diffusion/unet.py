"""A conditional 1-D U-Net for action sequences, in the style of Chi et al.'s diffusion policy.

Each level holds two residual blocks (Conv1d k=5, GroupNorm, Mish, twice, with FiLM
conditioning on the diffusion step and the observation features) and a stride-2 Conv1d for
downsampling; the decoder mirrors it with ConvTranspose1d (k=4, stride 2) upsampling and skip
connections. The rank-modulation adapter does not depend on this module: it is the reference
network for the examples, tests and benchmarks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from drift_policy.exceptions import PolicyInputError


class SinusoidalEmbedding(nn.Module):
    """The transformer's sinusoidal position code, applied to the diffusion step."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 2 or dim % 2:
            raise ValueError(f"SinusoidalEmbedding: dim must be an even number >= 2, got {dim}")
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        scale = math.log(10000.0) / max(half - 1, 1)
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * -scale)
        angles = t.float().unsqueeze(-1) * freqs
        return torch.cat((angles.sin(), angles.cos()), dim=-1)


class ConvNormMish(nn.Sequential):
    """Conv1d (same length), GroupNorm, Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, groups: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
        )


class FiLMResidualBlock(nn.Module):
    """Two ConvNormMish layers; the condition scales and shifts the first one's output (FiLM)."""

    def __init__(
        self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, groups: int, film_scale: bool
    ) -> None:
        super().__init__()
        self.c_out = c_out
        self.film_scale = film_scale
        self.conv1 = ConvNormMish(c_in, c_out, kernel_size, groups)
        self.conv2 = ConvNormMish(c_out, c_out, kernel_size, groups)
        self.cond = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, c_out * (2 if film_scale else 1)))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.conv1(x)
        film = self.cond(cond).unsqueeze(-1)
        if self.film_scale:
            scale, shift = film.chunk(2, dim=1)
            h = h * scale + shift
        else:
            h = h + film
        return self.conv2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Predicts the noise of a noisy action sequence.

    Args:
        input_dim: action dimension (channels of the sequence).
        global_cond_dim: size of the observation feature vector (0 for none).
        down_dims: channels per level; the paper's size is (512, 1024, 2048).
        diffusion_step_embed_dim: size of the diffusion-step embedding.
        kernel_size: of the residual blocks' convolutions (5 in Chi et al.).
        n_groups: GroupNorm groups.
        film_scale: FiLM with scale and shift (True) or shift only.

    ``forward(sample, timestep, global_cond)``: sample (B, T, input_dim), timestep (B,) or a
    scalar, global_cond (B, global_cond_dim); returns (B, T, input_dim). T must be divisible
    by 2 ** (len(down_dims) - 1).
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int = 0,
        down_dims: Sequence[int] = (256, 512, 1024),
        diffusion_step_embed_dim: int = 256,
        kernel_size: int = 5,
        n_groups: int = 8,
        film_scale: bool = True,
    ) -> None:
        super().__init__()
        dims = tuple(int(d) for d in down_dims)
        for name, value in (("input_dim", input_dim), ("kernel_size", kernel_size)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ConditionalUnet1D: {name} must be a positive int, got {value!r}")
        if not dims or any(d < 1 or d % n_groups for d in dims):
            raise ValueError(
                f"ConditionalUnet1D: down_dims must be non-empty multiples of n_groups={n_groups},"
                f" got {down_dims!r}"
            )
        if not isinstance(global_cond_dim, int) or global_cond_dim < 0:
            raise ValueError(
                f"ConditionalUnet1D: global_cond_dim must be >= 0, got {global_cond_dim!r}"
            )
        self.input_dim = input_dim
        self.global_cond_dim = global_cond_dim
        self.down_dims = dims
        step_dim = diffusion_step_embed_dim
        self.step_embedding = SinusoidalEmbedding(step_dim)
        self.step_encoder = nn.Sequential(
            nn.Linear(step_dim, step_dim * 4),
            nn.Mish(),
            nn.Linear(step_dim * 4, step_dim),
        )
        cond_dim = step_dim + global_cond_dim

        def block(c_in: int, c_out: int) -> FiLMResidualBlock:
            return FiLMResidualBlock(c_in, c_out, cond_dim, kernel_size, n_groups, film_scale)

        levels = list(zip((input_dim, *dims[:-1]), dims, strict=True))
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            sample = nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out), sample]))
        self.mid = nn.ModuleList([block(dims[-1], dims[-1]), block(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(levels[1:]):
            self.up.append(
                nn.ModuleList(
                    [
                        block(c_out * 2, c_in),
                        block(c_in, c_in),
                        nn.ConvTranspose1d(c_in, c_in, 4, 2, 1),
                    ]
                )
            )
        self.final = nn.Sequential(
            ConvNormMish(dims[0], dims[0], kernel_size, n_groups), nn.Conv1d(dims[0], input_dim, 1)
        )

    def forward(
        self, sample: Tensor, timestep: Tensor | int, global_cond: Tensor | None = None
    ) -> Tensor:
        if sample.dim() != 3 or sample.shape[-1] != self.input_dim:
            raise PolicyInputError(
                f"ConditionalUnet1D: sample must be (B, T, {self.input_dim}), got "
                f"{tuple(sample.shape)}"
            )
        factor = 2 ** (len(self.down_dims) - 1)
        if sample.shape[1] % factor:
            raise PolicyInputError(
                f"ConditionalUnet1D: horizon {sample.shape[1]} must be divisible by {factor}"
            )
        batch = sample.shape[0]
        t = torch.as_tensor(timestep, device=sample.device)
        t = t.expand(batch) if t.dim() == 0 else t
        cond = self.step_encoder(self.step_embedding(t).to(sample.dtype))
        if self.global_cond_dim:
            if global_cond is None or global_cond.shape != (batch, self.global_cond_dim):
                got = None if global_cond is None else tuple(global_cond.shape)
                raise PolicyInputError(
                    f"ConditionalUnet1D: global_cond must be ({batch}, {self.global_cond_dim}),"
                    f" got {got}"
                )
            cond = torch.cat((cond, global_cond), dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for block1, block2, downsample in self.down:
            x = block2(block1(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, cond)
        for block1, block2, upsample in self.up:
            x = torch.cat((x, skips.pop()), dim=1)
            x = upsample(block2(block1(x, cond), cond))
        return self.final(x).transpose(1, 2)
