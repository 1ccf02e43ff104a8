"""A diffusion policy after Chi et al.: observation encoders, a conditional U-Net that predicts
noise, DDPM training and DDIM sampling (diffusers' schedulers), normalised actions.

    policy = DiffusionPolicy(PolicyConfig(action_dim=10, obs_shapes={"state": (10,)}))
    policy.fit_normalizer({"action": actions, "state": states})   # dataset samples
    loss = policy.compute_loss({"obs": {"state": s}, "action": a})  # s (B, 2, 10), a (B, 16, 10)
    actions = policy.predict_action({"state": history})            # (B, 8, 10) to execute

With ``action_reference="agent_pos"`` (a state key laid out like the action) the policy
predicts each chunk relative to that observation's current frame, in the dimensions
``relative_action_dims`` (default all): the network learns the motion, the last frame is added
back to the sampled chunk. Fit the normaliser from windows then, so that it sees the relative
targets: ``policy.fit_normalizer({"obs": {...}, "action": (N, pred_horizon, A)})``.

``hidden_state_dims={"agent_pos": (9,)}`` hides dimensions of a state observation from the
encoder (they read as zero) while the reference still uses them. Hiding the gripper's measured
opening, which follows the last gripper command, keeps the policy from copying its own last
command (the "copycat" failure of behaviour cloning from proprioception): on the MVS pick and
place task a policy that saw it started closing the gripper in mid-air and never succeeded.

Images (``obs_shapes`` entries ``(C, H, W)``, uint8 or float in [0, 1]) are scaled to [-1, 1]
and, with ``crop_shape=(h, w)``, cropped as Chi et al. do: at random positions (one per frame,
drawn with the ``generator`` of ``compute_loss``) in training mode, at the centre in
evaluation mode, so call ``policy.eval()`` (or use the EMA copy, always in eval mode) before
acting. ``image_encoder="cnn"`` is the small GroupNorm CNN written here, ``"resnet18"``
torchvision's ResNet-18 with GroupNorm (the paper's; the ``vision`` extra); both pool with a
spatial softmax by default.

The U-Net is ``policy.noise_net``; rank modulation is applied to it
(``drift_policy.modulate(policy.noise_net)``). Evaluate the averaged weights of
:class:`drift_policy.EMA` (``EMA(policy)``, ``ema.update(policy)`` after every optimizer step,
``ema.averaged.predict_action(...)``): it stays exact across the U-Net's rank changes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import Tensor, nn

from drift_policy.diffusion.augment import crop_size
from drift_policy.diffusion.encoders import IMAGE_ENCODERS, POOLS, ObservationEncoder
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
    image_encoder: str = "cnn"  # "cnn" (ImageEncoder) or "resnet18" (needs the vision extra)
    image_widths: Sequence[int] = (32, 64, 128)  # the "cnn" encoder's stage widths
    image_pool: str = "spatial_softmax"  # or "avg"
    image_keypoints: int = 32  # spatial-softmax keypoints
    crop_shape: Sequence[int] | None = None  # (height, width): random crop in training
    action_reference: str | None = None
    relative_action_dims: Sequence[int] | None = None
    hidden_state_dims: Mapping[str, Sequence[int]] | None = None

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
        if self.action_reference is not None:
            shape = tuple(self.obs_shapes.get(self.action_reference, ()))
            if shape != (self.action_dim,):
                raise ValueError(
                    f"PolicyConfig: action_reference {self.action_reference!r} must be a state "
                    f"observation of shape ({self.action_dim},), got {shape or 'no such key'}"
                )
        if self.relative_action_dims is not None:
            dims = tuple(self.relative_action_dims)
            if self.action_reference is None or not all(
                isinstance(d, int) and 0 <= d < self.action_dim for d in dims
            ):
                raise ValueError(
                    f"PolicyConfig: relative_action_dims {dims!r} needs an action_reference and "
                    f"indices in [0, {self.action_dim})"
                )
        for key, dims in (self.hidden_state_dims or {}).items():
            shape = tuple(self.obs_shapes.get(key, ()))
            if len(shape) != 1 or not all(
                isinstance(d, int) and not isinstance(d, bool) and 0 <= d < shape[0] for d in dims
            ):
                raise ValueError(
                    f"PolicyConfig: hidden_state_dims[{key!r}] = {tuple(dims)!r} needs a state "
                    f"observation and indices within its shape, got shape {shape or 'no such key'}"
                )
        if self.image_encoder not in IMAGE_ENCODERS:
            raise ValueError(
                f"PolicyConfig: image_encoder must be one of {IMAGE_ENCODERS}, "
                f"got {self.image_encoder!r}"
            )
        if self.image_pool not in POOLS:
            raise ValueError(
                f"PolicyConfig: image_pool must be one of {POOLS}, got {self.image_pool!r}"
            )
        if self.crop_shape is not None:
            try:
                crop = crop_size(tuple(self.crop_shape))
            except (TypeError, ValueError):
                raise ValueError(
                    f"PolicyConfig: crop_shape must be (height, width) of positive ints, got "
                    f"{self.crop_shape!r}"
                ) from None
            for key, shape in self.obs_shapes.items():
                if len(shape) == 3 and (crop[0] > shape[1] or crop[1] > shape[2]):
                    raise ValueError(
                        f"PolicyConfig: crop_shape {crop} exceeds image {key!r} of shape "
                        f"{tuple(shape)}"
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


def timestep_count(share: float | None, total: int) -> int:
    """How many of the ``total`` diffusion timesteps, from the clean end, a loss restricted to
    ``share`` of them draws from: ``ceil(share * total)`` (at least 1), ``total`` for None."""
    if share is None:
        return total
    if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 < share <= 1:
        raise PolicyInputError(f"timestep_share must be None or a number in (0, 1], got {share!r}")
    return max(1, math.ceil(round(share * total, 9)))  # 0.07 * 100 is 7.000000000000001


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
            image_encoder=config.image_encoder,
            image_pool=config.image_pool,
            image_keypoints=config.image_keypoints,
            crop_shape=config.crop_shape,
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
        mask = torch.zeros(config.action_dim)
        if config.action_reference is not None:
            chosen = config.relative_action_dims
            mask[list(range(config.action_dim)) if chosen is None else list(chosen)] = 1.0
        self.register_buffer("relative_mask", mask, persistent=False)
        for key in self.state_keys:
            keep = torch.ones(shapes[key][0])
            keep[list((config.hidden_state_dims or {}).get(key, ()))] = 0.0
            self.register_buffer(f"_{key}_visible", keep, persistent=False)
        self.train_scheduler = DDPMScheduler(**_scheduler_config(config.num_train_timesteps))
        self.sample_scheduler = DDIMScheduler(
            **_scheduler_config(config.num_train_timesteps), set_alpha_to_one=True
        )

    @property
    def obs_horizon(self) -> int:
        return self.config.obs_horizon

    @property
    def pred_horizon(self) -> int:
        return self.config.pred_horizon

    @property
    def action_horizon(self) -> int:
        return self.config.action_horizon

    def _reference(self, obs: Mapping[str, Tensor]) -> Tensor | None:
        """The current frame of the action reference, masked to the relative dims (B, 1, A)."""
        key = self.config.action_reference
        if key is None:
            return None
        current = obs[key][:, -1:].float()
        return current * self.relative_mask.to(current.device)

    def fit_normalizer(self, data: Mapping[str, object]) -> None:
        """Fit action and state ranges from dataset samples.

        Either flat samples ``{"action": (N, A), key: (N, D)}``, or a batch of training
        windows ``{"obs": {key: (N, obs_horizon, D)}, "action": (N, pred_horizon, A)}``; the
        latter is needed with ``action_reference`` (the ranges are those of the relative
        targets).
        """
        if "obs" not in data:
            if self.config.action_reference is not None:
                raise PolicyInputError(
                    "fit_normalizer: with action_reference, pass training windows "
                    "{'obs': {...}, 'action': (N, pred_horizon, A)}"
                )
            self.normalizer.fit(data)  # type: ignore[arg-type]
            return
        obs = data["obs"]
        action = torch.as_tensor(data["action"], dtype=torch.float32)
        if not isinstance(obs, Mapping) or action.dim() != 3:
            raise PolicyInputError(
                "fit_normalizer: windows need 'obs' as a dict and 'action' as (N, T, A)"
            )
        states = {k: torch.as_tensor(obs[k], dtype=torch.float32) for k in self.state_keys}
        reference = self._reference(states) if self.config.action_reference else None
        if reference is not None:
            action = action - reference
        self.normalizer.fit({"action": action, **states})

    def _encode(
        self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> Tensor:
        """Normalised states and images through the observation encoder; images are cropped
        there (random positions from ``generator`` in training mode, the centre in eval)."""
        if not isinstance(obs, Mapping):
            raise PolicyInputError(
                f"observations must be a dict of tensors, got {type(obs).__name__}"
            )
        self.obs_encoder.check(obs)
        device = next(self.parameters()).device
        prepared = {}
        for key in self.state_keys:
            visible = getattr(self, f"_{key}_visible")
            prepared[key] = self.normalizer.normalize(key, obs[key].to(device).float()) * visible
        for key in self.image_keys:
            prepared[key] = normalize_image(obs[key].to(device))
        return self.obs_encoder(prepared, generator)

    def compute_loss(
        self,
        batch: Mapping[str, object],
        generator: torch.Generator | None = None,
        timestep_share: float | None = None,
    ) -> Tensor:
        """DDPM noise-prediction loss on ``{"obs": {...}, "action": (B, pred_horizon, A)}``.

        ``timestep_share`` restricts the diffusion timesteps the loss draws to the final
        denoising steps, those nearest the clean action: ``t`` uniform in ``[0, ceil(share *
        num_train_timesteps))`` instead of every step (the paper's DSR variant trains online
        on the last 10 %); None: every timestep."""
        cfg = self.config
        high = timestep_count(timestep_share, cfg.num_train_timesteps)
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
        cond = self._encode(obs, generator)  # type: ignore[arg-type]
        if action.shape[0] != cond.shape[0]:
            raise PolicyInputError(
                f"compute_loss: {action.shape[0]} actions but {cond.shape[0]} observations"
            )
        device = cond.device
        target = action.to(device).float()
        reference = self._reference(obs)  # type: ignore[arg-type]
        if reference is not None:
            target = target - reference.to(device)
        target = self.normalizer.normalize("action", target)
        noise = torch.randn(target.shape, generator=generator, device=device)
        steps = torch.randint(0, high, (target.shape[0],), generator=generator, device=device)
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
        cond = self._encode(obs, generator)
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
        reference = self._reference(obs)
        if reference is not None:
            actions = actions + reference.to(device)
        start = cfg.obs_horizon - 1
        chunk = actions[:, start : start + cfg.action_horizon]
        return chunk[0] if single else chunk
