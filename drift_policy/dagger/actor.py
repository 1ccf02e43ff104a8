"""The learner as an actor: observation histories in, action chunks out (numpy both ways)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from drift_policy.dagger.rollout import Actor


def to_torch(obs: Mapping[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    """Numpy observation batches to tensors; images (B, T, H, W, C) uint8 become
    (B, T, C, H, W)."""
    out = {}
    for key, value in obs.items():
        tensor = torch.as_tensor(np.ascontiguousarray(value))
        if tensor.dim() == 5 and tensor.dtype == torch.uint8 and tensor.shape[-1] in (1, 3, 4):
            tensor = tensor.permute(0, 1, 4, 2, 3)
        out[key] = tensor.to(device)
    return out


def policy_actor(policy: nn.Module, device: torch.device, generator: torch.Generator) -> Actor:
    """An actor that samples ``policy.predict_action`` in eval mode, without gradients (the
    policy's train/eval mode is restored after each call)."""

    def act(obs: dict[str, np.ndarray]) -> np.ndarray:
        was_training = policy.training
        policy.eval()
        with torch.no_grad():
            chunk = policy.predict_action(to_torch(obs, device), generator=generator)
        policy.train(was_training)
        return chunk.detach().cpu().numpy()

    return act
