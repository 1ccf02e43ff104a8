"""LeRobot's DiffusionPolicy as the learner of DRIFT-DAgger.

:class:`~drift_policy.dagger.DaggerRunner` trains any ``nn.Module`` with ``compute_loss``,
``predict_action``, the three horizons and, optionally, ``fit_normalizer``. LeRobot's policy
has its own names for these (``forward`` returns the loss, ``generate_actions`` samples, the
horizons are ``n_obs_steps``, ``horizon`` and ``n_action_steps``) and leaves normalisation to
processors outside the model. :class:`LeRobotLearner` supplies that interface:

- observations keep LeRobot's feature names: give the runner ``obs_names`` such as
  ``{"observation.state": "agent_pos", "observation.environment_state":
  "environment_state"}`` (and ``"observation.images.viewpoint": "pixels/viewpoint"`` with
  images);
- normalisation follows the policy config's ``normalization_mapping`` (LeRobot's modes:
  ``MIN_MAX`` to [-1, 1], ``MEAN_STD``, ``IDENTITY``), with statistics fitted on the
  demonstrations when a run starts; they are buffers, so checkpoints carry them;
- rank modulation adapts ``LeRobotLearner.ADAPT``, the policy's U-Net (``adapt=`` of the
  runner);
- :meth:`LeRobotLearner.save_pretrained` writes the policy and LeRobot's processors with the
  fitted statistics, which ``lerobot-eval`` and ``DiffusionPolicy.from_pretrained`` load.

LeRobot's loss draws its noise and timesteps from torch's global generator, not from the
runner's: a run is reproducible when the caller seeds torch (``torch.manual_seed``), not by
the runner's seed alone. Needs ``lerobot`` 0.6 (Python 3.12).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from drift_policy.exceptions import PolicyInputError

try:
    from lerobot.configs import FeatureType, NormalizationMode
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
except ImportError as exc:  # the cause is chained
    raise ImportError(
        "drift_policy.dagger.lerobot needs LeRobot 0.6 (Python 3.12 or newer), which is not "
        'installed: pip install "lerobot[diffusion]>=0.6,<0.7"'
    ) from exc

EPS = 1e-8  # as LeRobot's normaliser
STATS = ("min", "max", "mean", "std")


def _buffer(key: str, stat: str) -> str:
    return f"stat_{key.replace('.', '__')}_{stat}"


class LeRobotLearner(nn.Module):
    """A LeRobot ``DiffusionPolicy`` with the interface DRIFT-DAgger's runner trains."""

    ADAPT = "policy.diffusion.unet"

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        if not isinstance(policy, DiffusionPolicy):
            raise PolicyInputError(
                f"LeRobotLearner: policy must be a lerobot DiffusionPolicy, got "
                f"{type(policy).__name__}"
            )
        self.policy = policy
        cfg = policy.config
        self.features = {**cfg.input_features, **cfg.output_features}
        self.image_keys = [k for k, f in self.features.items() if f.type is FeatureType.VISUAL]
        for key, feature in self.features.items():
            shape = (feature.shape[0], 1, 1) if key in self.image_keys else tuple(feature.shape)
            for stat in STATS:
                self.register_buffer(_buffer(key, stat), torch.full(shape, float("nan")))

    @property
    def obs_horizon(self) -> int:
        return self.policy.config.n_obs_steps

    @property
    def pred_horizon(self) -> int:
        return self.policy.config.horizon

    @property
    def action_horizon(self) -> int:
        return self.policy.config.n_action_steps

    # -- statistics and normalisation ----------------------------------------------------

    def _mode(self, key: str) -> NormalizationMode:
        return self.policy.config.normalization_mapping.get(
            self.features[key].type.name, NormalizationMode.IDENTITY
        )

    def _stat(self, key: str, stat: str) -> Tensor:
        return getattr(self, _buffer(key, stat))

    def fit_normalizer(self, data: Mapping[str, Any]) -> None:
        """Statistics of every feature over training windows ``{"obs": {key: (N, T, ...)},
        "action": (N, horizon, A)}`` (images (N, T, H, W, C) uint8, as stored)."""
        obs = data["obs"]
        for key in self.features:
            if key == "action":
                values = torch.as_tensor(np.asarray(data["action"]), dtype=torch.float64)
            elif key in obs:
                values = torch.as_tensor(np.asarray(obs[key]))
            else:
                raise PolicyInputError(
                    f"fit_normalizer: the policy reads {key!r}, which the windows lack "
                    f"(they have {sorted(obs)}); name it in the runner's obs_names"
                )
            if key in self.image_keys:  # per channel, over every pixel, in [0, 1]
                values = values.movedim(-1, 0).reshape(values.shape[-1], -1).double() / 255.0
                found = {
                    "min": values.amin(1), "max": values.amax(1),
                    "mean": values.mean(1), "std": values.std(1),
                }  # fmt: skip
                found = {k: v.reshape(-1, 1, 1) for k, v in found.items()}
            else:
                flat = values.double().reshape(-1, values.shape[-1])
                found = {
                    "min": flat.amin(0), "max": flat.amax(0),
                    "mean": flat.mean(0), "std": flat.std(0),
                }  # fmt: skip
            for stat, value in found.items():
                self._stat(key, stat).copy_(value.float())

    def _normalise(self, key: str, x: Tensor, inverse: bool = False) -> Tensor:
        mode = self._mode(key)
        if mode is NormalizationMode.IDENTITY:
            return x
        if torch.isnan(self._stat(key, "mean")).any():
            raise PolicyInputError(
                f"LeRobotLearner: no statistics for {key!r}; call fit_normalizer first"
            )
        if mode is NormalizationMode.MIN_MAX:
            low, high = self._stat(key, "min"), self._stat(key, "max")
            span = high - low + EPS
            return (x + 1) / 2 * span + low if inverse else 2 * (x - low) / span - 1
        mean, std = self._stat(key, "mean"), self._stat(key, "std") + EPS
        return x * std + mean if inverse else (x - mean) / std

    def _lerobot_batch(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        device = next(self.policy.parameters()).device
        batch = {}
        for key in self.policy.config.input_features:
            if key not in obs:
                raise PolicyInputError(f"the policy reads {key!r}; the batch has {sorted(obs)}")
            value = obs[key].to(device)
            if key in self.image_keys:  # (B, T, C, H, W) uint8 -> float in [0, 1]
                value = value.float() / 255.0
            batch[key] = self._normalise(key, value.float())
        return batch

    # -- what the runner calls ----------------------------------------------------------

    def compute_loss(
        self, batch: Mapping[str, Any], generator: torch.Generator | None = None
    ) -> Tensor:
        """LeRobot's diffusion loss on ``{"obs": {...}, "action": (B, horizon, A)}``."""
        lerobot = self._lerobot_batch(batch["obs"])
        action = batch["action"].to(next(self.policy.parameters()).device).float()
        lerobot["action"] = self._normalise("action", action)
        lerobot["action_is_pad"] = torch.zeros(
            action.shape[:2], dtype=torch.bool, device=action.device
        )
        loss, _ = self.policy.forward(lerobot)
        return loss

    def predict_action(
        self, obs_history: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> Tensor:
        """An action chunk ``(B, n_action_steps, A)`` from the current step on; the initial
        noise is drawn from ``generator``."""
        batch = self._lerobot_batch(obs_history)
        cfg = self.policy.config
        if self.image_keys:
            batch["observation.images"] = torch.stack([batch[k] for k in self.image_keys], dim=-4)
        first = next(iter(batch.values()))
        action_dim = cfg.action_feature.shape[0]
        noise = torch.randn(
            (first.shape[0], cfg.horizon, action_dim), generator=generator, device=first.device
        )
        normalised = self.policy.diffusion.generate_actions(batch, noise=noise)
        return self._normalise("action", normalised, inverse=True)

    # -- handing the result to LeRobot -------------------------------------------------

    def dataset_stats(self) -> dict[str, dict[str, Tensor]]:
        """The fitted statistics in LeRobot's layout (``{feature: {stat: tensor}}``)."""
        return {key: {s: self._stat(key, s).clone() for s in STATS} for key in self.features}

    def save_pretrained(self, folder: str | Path) -> None:
        """The policy and LeRobot's pre- and post-processors (with these statistics) into
        ``folder``, as ``lerobot-train`` saves them."""
        from lerobot.policies.factory import make_pre_post_processors

        pre, post = make_pre_post_processors(self.policy.config, dataset_stats=self.dataset_stats())
        self.policy.save_pretrained(folder)
        pre.save_pretrained(folder)
        post.save_pretrained(folder)
