"""Per-dimension normalisation of actions and low-dimensional observations to [-1, 1].

Statistics are buffers, so they travel with the policy's state dict. Dimensions that are
constant in the data are centred and left unscaled by ``normalize`` (their range would be
zero), and ``unnormalize`` returns the constant for them: a dimension the data never varies
(the MVS gripper's roll and pitch targets, say) is not given the model's error at the unit
scale. Images are not fitted: uint8 images are divided by 255, then every image is mapped from
[0, 1] to [-1, 1].
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from drift_policy.exceptions import PolicyInputError


class RangeNormalizer(nn.Module):
    """Min-max normalisation for a fixed set of keys, each with a per-dimension range."""

    def __init__(self, dims: Mapping[str, int], eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.keys = tuple(dims)
        for key, dim in dims.items():
            self.register_buffer(f"{key}_offset", torch.zeros(dim))
            self.register_buffer(f"{key}_scale", torch.ones(dim))
            self.register_buffer(f"{key}_constant", torch.zeros(dim, dtype=torch.bool))
        self.register_buffer("fitted", torch.tensor(False))

    def fit(self, data: Mapping[str, Tensor]) -> None:
        """Set each key's range from samples shaped (..., dim)."""
        for key in self.keys:
            if key not in data:
                raise PolicyInputError(f"normalizer: data for key {key!r} is missing")
            values = torch.as_tensor(data[key], dtype=torch.float32)
            offset = getattr(self, f"{key}_offset")
            if values.shape[-1] != offset.numel() or values.numel() == 0:
                raise PolicyInputError(
                    f"normalizer: {key!r} data must be (..., {offset.numel()}), got "
                    f"{tuple(values.shape)}"
                )
            if not torch.isfinite(values).all():
                raise PolicyInputError(f"normalizer: {key!r} data holds NaN or infinite values")
            flat = values.reshape(-1, values.shape[-1])
            low, high = flat.min(0).values, flat.max(0).values
            half = (high - low) / 2
            scale = torch.where(half > self.eps, half, torch.ones_like(half))
            offset.copy_((high + low) / 2)
            getattr(self, f"{key}_scale").copy_(scale)
            getattr(self, f"{key}_constant").copy_(half <= self.eps)
        self.fitted.fill_(True)

    def _require(self, key: str) -> tuple[Tensor, Tensor]:
        if not bool(self.fitted):
            raise PolicyInputError(
                "normalizer: not fitted; call fit_normalizer with dataset samples"
            )
        if key not in self.keys:
            raise PolicyInputError(f"normalizer: unknown key {key!r} (known: {list(self.keys)})")
        return getattr(self, f"{key}_offset"), getattr(self, f"{key}_scale")

    def normalize(self, key: str, x: Tensor) -> Tensor:
        offset, scale = self._require(key)
        return (x - offset.to(x.dtype)) / scale.to(x.dtype)

    def unnormalize(self, key: str, x: Tensor) -> Tensor:
        """The inverse of :meth:`normalize`; dimensions constant in the data give the constant."""
        offset, scale = self._require(key)
        offset = offset.to(x.dtype)
        y = x * scale.to(x.dtype) + offset
        constant = getattr(self, f"{key}_constant")
        return torch.where(constant, offset, y) if bool(constant.any()) else y


def normalize_image(x: Tensor) -> Tensor:
    """uint8 [0, 255] or float [0, 1] images to float [-1, 1]."""
    if x.dtype == torch.uint8:
        x = x.float() / 255.0
    return x * 2.0 - 1.0
