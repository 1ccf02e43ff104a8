"""A diffusion policy after Chi et al.: observation encoders, a conditional U-Net that predicts
noise, DDPM training and DDIM sampling (diffusers' schedulers), normalised actions.

    policy = DiffusionPolicy(PolicyConfig(action_dim=10, obs_shapes={"state": (10,)}))
    policy.fit_normalizer({"action": actions, "state": states})   # dataset samples
    loss = policy.compute_loss({"obs": {"state": s}, "action": a})  # s (B, 2, 10), a (B, 16, 10)
    actions = policy.predict_action({"state": history})            # (B, 8, 10) to execute

The U-Net is ``policy.noise_net``; rank modulation is applied to it
(``drift_policy.modulate(policy.noise_net)``). Use :class:`drift_policy.diffusion.EMA` for the
averaged weights used at evaluation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import Tensor, nn

from drift_policy.diffusion.encoders import ObservationEncoder
from drift_policy.diffusion.normalizer import RangeNormalizer, normalize_image
from drift_policy.diffusion.unet import ConditionalUnet1D
from drift_policy.exceptions import PolicyInputError


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Sizes and diffusion settings; the defaults follow Chi et al. and the DRIFT paper."""

    action_dim: int
    obs_shapes: Mapping[str, Sequence[int]]
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8
    down_dims: Sequence[int] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 256
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    state_feature_dim: int | None = None
    image_feature_dim: int = 64
    image_widths: Sequence[int] = (32, 64, 128)

    def __post_init__(self) -> None:
        for name in (
            "action_dim",
            "obs_horizon",
            "pred_horizon",
            "action_horizon",
            "num_train_timesteps",
            "num_inference_steps",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"PolicyConfig: {name} must be a positive int, got {value!r}")
        if self.obs_horizon - 1 + self.action_horizon > self.pred_horizon:
            raise ValueError(
                f"PolicyConfig: obs_horizon - 1 + action_horizon = "
                f"{self.obs_horizon - 1 + self.action_horizon} exceeds pred_horizon "
                f"{self.pred_horizon}"
            )
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(
                f"PolicyConfig: num_inference_steps {self.num_inference_steps} exceeds "
                f"num_train_timesteps {self.num_train_timesteps}"
            )


def _scheduler_config(steps: int) -> dict:
    # Chi et al.'s choice: squared-cosine betas, clipped samples, epsilon prediction.
    return {
        "num_train_timesteps": steps,
        "beta_schedule": "squaredcos_cap_v2",
        "clip_sample": True,
        "prediction_type": "epsilon",
    }


class DiffusionPolicy(nn.Module):
    """See the module docstring. ``compute_loss`` and ``predict_action`` validate their input."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        if not isinstance(config, PolicyConfig):
            raise TypeError(f"DiffusionPolicy: config must be a PolicyConfig, got {config!r}")
        self.config = config
        self.obs_encoder = ObservationEncoder(
            config.obs_shapes,
            config.obs_horizon,
            state_feature_dim=config.state_feature_dim,
            image_feature_dim=config.image_feature_dim,
            image_widths=config.image_widths,
        )
        self.noise_net = ConditionalUnet1D(
            config.action_dim,
            self.obs_encoder.out_dim,
            down_dims=config.down_dims,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
        )
        shapes = self.obs_encoder.obs_shapes
        self.state_keys = tuple(k for k, s in shapes.items() if len(s) == 1)
        self.image_keys = tuple(k for k, s in shapes.items() if len(s) == 3)
        dims = {"action": config.action_dim} | {k: shapes[k][0] for k in self.state_keys}
        self.normalizer = RangeNormalizer(dims)
        self.train_scheduler = DDPMScheduler(**_scheduler_config(config.num_train_timesteps))
        self.sample_scheduler = DDIMScheduler(
            **_scheduler_config(config.num_train_timesteps), set_alpha_to_one=True
        )

    def fit_normalizer(self, data: Mapping[str, Tensor]) -> None:
        """Fit action and state ranges from dataset samples: ``{"action": (N, A), key: (N, D)}``."""
        self.normalizer.fit(data)

    def _encode(self, obs: Mapping[str, Tensor]) -> Tensor:
        if not isinstance(obs, Mapping):
            raise PolicyInputError(
                f"observations must be a dict of tensors, got {type(obs).__name__}"
            )
        self.obs_encoder.check(obs)
        device = next(self.parameters()).device
        prepared = {}
        for key in self.state_keys:
            prepared[key] = self.normalizer.normalize(key, obs[key].to(device).float())
        for key in self.image_keys:
            prepared[key] = normalize_image(obs[key].to(device))
        return self.obs_encoder(prepared)

    def compute_loss(
        self, batch: Mapping[str, object], generator: torch.Generator | None = None
    ) -> Tensor:
        """DDPM noise-prediction loss on ``{"obs": {...}, "action": (B, pred_horizon, A)}``."""
        cfg = self.config
        if not isinstance(batch, Mapping) or "obs" not in batch or "action" not in batch:
            raise PolicyInputError("compute_loss: batch must be a dict with 'obs' and 'action'")
        action = batch["action"]
        if (
            not isinstance(action, Tensor)
            or action.dim() != 3
            or tuple(action.shape[1:])
            != (
                cfg.pred_horizon,
                cfg.action_dim,
            )
        ):
            got = tuple(action.shape) if isinstance(action, Tensor) else type(action).__name__
            raise PolicyInputError(
                f"compute_loss: action must be (B, {cfg.pred_horizon}, {cfg.action_dim}), got {got}"
            )
        if not torch.isfinite(action).all():
            raise PolicyInputError("compute_loss: action holds NaN or infinite values")
        obs = batch["obs"]
        cond = self._encode(obs)  # type: ignore[arg-type]
        if action.shape[0] != cond.shape[0]:
            raise PolicyInputError(
                f"compute_loss: {action.shape[0]} actions but {cond.shape[0]} observations"
            )
        device = cond.device
        target = self.normalizer.normalize("action", action.to(device).float())
        noise = torch.randn(target.shape, generator=generator, device=device)
        steps = torch.randint(
            0, cfg.num_train_timesteps, (target.shape[0],), generator=generator, device=device
        )
        noisy = self.train_scheduler.add_noise(target, noise, steps)
        return F.mse_loss(self.noise_net(noisy, steps, cond), noise)

    @torch.no_grad()
    def predict_action(
        self, obs_history: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> Tensor:
        """Sample an action chunk: ``(B, action_horizon, A)``, starting at the current step.

        Each observation is ``(B, obs_horizon, *shape)``, or ``(obs_horizon, *shape)`` for a
        single sample (then the result has no batch dimension either). DDIM with
        ``num_inference_steps`` steps and eta 0: deterministic given ``generator``.
        """
        cfg = self.config
        if not isinstance(obs_history, Mapping):
            raise PolicyInputError(
                f"predict_action: obs_history must be a dict, got {type(obs_history).__name__}"
            )
        shapes = self.obs_encoder.obs_shapes
        single = all(
            isinstance(v, Tensor) and k in shapes and v.dim() == len(shapes[k]) + 1
            for k, v in obs_history.items()
        )
        obs = {k: v.unsqueeze(0) for k, v in obs_history.items()} if single else obs_history
        cond = self._encode(obs)
        device = cond.device
        sample = torch.randn(
            (cond.shape[0], cfg.pred_horizon, cfg.action_dim), generator=generator, device=device
        )
        scheduler = self.sample_scheduler
        scheduler.set_timesteps(cfg.num_inference_steps, device=device)
        for t in scheduler.timesteps:
            eps = self.noise_net(sample, t, cond)
            sample = scheduler.step(eps, t, sample, eta=0.0).prev_sample
        actions = self.normalizer.unnormalize("action", sample)
        start = cfg.obs_horizon - 1
        chunk = actions[:, start : start + cfg.action_horizon]
        return chunk[0] if single else chunk
