"""Observation encoders written for this package (no torchvision, nothing pretrained).

- :class:`StateEncoder`: an MLP for low-dimensional observations (proprioception).
- :class:`ImageEncoder`: a small ResNet-style CNN with GroupNorm (batch statistics would couple
  samples and misbehave with EMA weights, as Chi et al. noted) and global average pooling.
- :class:`ObservationEncoder`: one encoder per observation key (1-D shapes are states,
  (C, H, W) shapes are images); features of all keys and all history frames are concatenated
  into the U-Net's global condition.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from drift_policy.exceptions import PolicyInputError


def _check_positive(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


class StateEncoder(nn.Module):
    """MLP: Linear, Mish, ..., Linear. ``hidden=()`` gives a single linear map."""

    def __init__(self, in_dim: int, out_dim: int, hidden: Sequence[int] = (256,)) -> None:
        super().__init__()
        dims = [_check_positive("StateEncoder in_dim", in_dim)]
        dims += [_check_positive("StateEncoder hidden", h) for h in hidden]
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            layers += [nn.Linear(a, b), nn.Mish()]
        layers.append(nn.Linear(dims[-1], _check_positive("StateEncoder out_dim", out_dim)))
        self.net = nn.Sequential(*layers)
        self.out_dim = out_dim

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class _ResBlock2d(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, groups: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
            nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False),
            nn.GroupNorm(groups, c_out),
        )
        self.skip = (
            nn.Identity()
            if stride == 1 and c_in == c_out
            else nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.GroupNorm(groups, c_out)
            )
        )
        self.act = nn.Mish()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.body(x) + self.skip(x))


class ImageEncoder(nn.Module):
    """A small GroupNorm ResNet: stem, one stride-2 residual block per width, average pool,
    linear projection to ``out_dim``. Expects images scaled to [-1, 1]."""

    def __init__(
        self,
        in_channels: int = 3,
        out_dim: int = 64,
        widths: Sequence[int] = (32, 64, 128),
        groups: int = 8,
    ) -> None:
        super().__init__()
        _check_positive("ImageEncoder in_channels", in_channels)
        widths = [_check_positive("ImageEncoder widths", w) for w in widths]
        if not widths or any(w % groups for w in widths):
            raise ValueError(
                f"ImageEncoder: widths must be multiples of groups={groups}, got {widths}"
            )
        self.in_channels = in_channels
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, widths[0], 3, 1, 1, bias=False),
            nn.GroupNorm(groups, widths[0]),
            nn.Mish(),
        )
        blocks = []
        for a, b in zip([widths[0], *widths[:-1]], widths, strict=True):
            blocks.append(_ResBlock2d(a, b, 2, groups))
        self.blocks = nn.Sequential(*blocks)
        self.proj = nn.Linear(widths[-1], _check_positive("ImageEncoder out_dim", out_dim))
        self.out_dim = out_dim

    def forward(self, x: Tensor) -> Tensor:
        h = self.blocks(self.stem(x))
        return self.proj(h.mean(dim=(-2, -1)))


class ObservationEncoder(nn.Module):
    """Encodes a dict of observation histories into one feature vector per sample.

    ``obs_shapes`` maps keys to per-frame shapes: ``(D,)`` for a state vector, ``(C, H, W)``
    for an image. ``forward(obs)`` takes ``{key: (B, obs_horizon, *shape)}`` (already
    normalised) and returns ``(B, obs_horizon * feature_dim)``.
    """

    def __init__(
        self,
        obs_shapes: Mapping[str, Sequence[int]],
        obs_horizon: int,
        state_feature_dim: int | None = None,
        image_feature_dim: int = 64,
        state_hidden: Sequence[int] = (256,),
        image_widths: Sequence[int] = (32, 64, 128),
    ) -> None:
        super().__init__()
        if not obs_shapes:
            raise ValueError("ObservationEncoder: obs_shapes is empty")
        self.obs_shapes = {k: tuple(int(d) for d in v) for k, v in obs_shapes.items()}
        self.obs_horizon = _check_positive("ObservationEncoder obs_horizon", obs_horizon)
        self.encoders = nn.ModuleDict()
        width = 0
        for key, shape in self.obs_shapes.items():
            if len(shape) == 1:
                if state_feature_dim is None:
                    self.encoders[key] = nn.Identity()
                    width += shape[0]
                else:
                    self.encoders[key] = StateEncoder(shape[0], state_feature_dim, state_hidden)
                    width += state_feature_dim
            elif len(shape) == 3:
                self.encoders[key] = ImageEncoder(shape[0], image_feature_dim, image_widths)
                width += image_feature_dim
            else:
                raise ValueError(
                    f"ObservationEncoder: key {key!r} has shape {shape}; use (D,) or (C, H, W)"
                )
        self.feature_dim = width
        self.out_dim = width * obs_horizon

    def check(self, obs: Mapping[str, Tensor]) -> int:
        """Validate keys, shapes and values; returns the batch size."""
        batch = None
        for key, shape in self.obs_shapes.items():
            if key not in obs:
                raise PolicyInputError(f"observation key {key!r} is missing (got {sorted(obs)})")
            value = obs[key]
            expected = (self.obs_horizon, *shape)
            if not isinstance(value, Tensor) or tuple(value.shape[1:]) != expected:
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise PolicyInputError(f"observation {key!r} must be (B, *{expected}), got {got}")
            if value.is_floating_point() and not torch.isfinite(value).all():
                raise PolicyInputError(f"observation {key!r} holds NaN or infinite values")
            if batch is None:
                batch = value.shape[0]
            elif value.shape[0] != batch:
                raise PolicyInputError(
                    f"observation {key!r} has batch {value.shape[0]}, other keys {batch}"
                )
        assert batch is not None
        return batch

    def forward(self, obs: Mapping[str, Tensor]) -> Tensor:
        batch = self.check(obs)
        features = []
        for key, shape in self.obs_shapes.items():
            frames = obs[key].reshape(batch * self.obs_horizon, *shape)
            features.append(self.encoders[key](frames).reshape(batch, self.obs_horizon, -1))
        return torch.cat(features, dim=-1).reshape(batch, -1)
