"""Observation encoders of the reference diffusion policy (nothing pretrained, nothing downloaded).

- :class:`StateEncoder`: an MLP for low-dimensional observations (proprioception).
- :class:`ImageEncoder`: a small ResNet-style CNN with GroupNorm, written here: the CPU-sized
  encoder.
- :class:`ResNet18Encoder`: torchvision's ResNet-18 (``weights=None``) with GroupNorm in place of
  BatchNorm, the image encoder of Chi et al. and of the DRIFT paper; needs the ``vision`` extra.
- :class:`SpatialSoftmax`: the pooling Chi et al. use in place of global average pooling.
- :class:`ObservationEncoder`: one encoder per observation key (1-D shapes are states,
  (C, H, W) shapes are images, cropped first when a crop size is set); features of all keys
  and all history frames are concatenated into the U-Net's global condition.

GroupNorm everywhere, never BatchNorm: batch statistics couple the samples of a batch and
disagree with the EMA weights used at evaluation, which is why Chi et al. replaced it.
"""

from __future__ import annotations

import importlib.metadata
import itertools
from collections.abc import Callable, Mapping, Sequence

import torch
from torch import Tensor, nn

from drift_policy.diffusion.augment import RandomCrop, crop_size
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


POOLS = ("spatial_softmax", "avg")
IMAGE_ENCODERS = ("cnn", "resnet18")
VISION_EXTRA = 'pip install "drift-mvs[vision]"'


class SpatialSoftmax(nn.Module):
    """Keypoints from a feature map: a 1x1 convolution to ``keypoints`` maps, a softmax over
    each map's pixels, and the expected (x, y) image coordinate under it, in [-1, 1].

    ``(N, C, H, W) -> (N, 2 * keypoints)``, laid out ``x_1, y_1, x_2, y_2, ...``. Unlike
    average pooling it keeps *where* a feature fires, which a policy that reaches for an
    object needs (Chi et al., after Levine et al.'s deep spatial autoencoders).
    """

    def __init__(self, in_channels: int, keypoints: int = 32) -> None:
        super().__init__()
        _check_positive("SpatialSoftmax in_channels", in_channels)
        self.keypoints = _check_positive("SpatialSoftmax keypoints", keypoints)
        self.net = nn.Conv2d(in_channels, keypoints, 1)
        self.out_dim = 2 * keypoints

    def forward(self, x: Tensor) -> Tensor:
        maps = self.net(x)
        n, k, h, w = maps.shape
        weights = torch.softmax(maps.reshape(n, k, h * w), dim=-1).reshape(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=weights.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=weights.dtype)
        expected_x = (weights.sum(dim=2) * xs).sum(dim=-1)  # (N, K)
        expected_y = (weights.sum(dim=3) * ys).sum(dim=-1)
        return torch.stack([expected_x, expected_y], dim=-1).reshape(n, 2 * k)


class _Head(nn.Module):
    """Pooling (spatial softmax or global average) and a linear map to ``out_dim``."""

    def __init__(self, channels: int, out_dim: int, pool: str, keypoints: int) -> None:
        super().__init__()
        if pool not in POOLS:
            raise ValueError(f"image pool must be one of {POOLS}, got {pool!r}")
        self.pool = SpatialSoftmax(channels, keypoints) if pool == "spatial_softmax" else None
        width = channels if self.pool is None else self.pool.out_dim
        self.proj = nn.Linear(width, _check_positive("image out_dim", out_dim))

    def forward(self, h: Tensor) -> Tensor:
        pooled = h.mean(dim=(-2, -1)) if self.pool is None else self.pool(h)
        return self.proj(pooled)


class _ResBlock2d(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, groups: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False),
            nn.GroupNorm(groups, c_out),
            nn.ReLU(inplace=True),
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
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.body(x) + self.skip(x))


class ImageEncoder(nn.Module):
    """A small GroupNorm ResNet for CPU training: a 3x3 stride-2 stem, one stride-2 residual
    block per width, then ``pool`` (``"spatial_softmax"`` with ``keypoints``, or ``"avg"``)
    and a linear map to ``out_dim``. Expects images scaled to [-1, 1].

    The stem halves the resolution at once (as ResNets' stems do): a full-resolution first
    block costs most of the encoder's time for little gain on 84x84 crops. ReLU, as in
    ResNets, not the U-Net's Mish: measured on 128 84x84 crops (widths (16, 32), one thread,
    forward and backward), Mish made the encoder 1.4x slower (411 against 293 ms).
    """

    def __init__(
        self,
        in_channels: int = 3,
        out_dim: int = 64,
        widths: Sequence[int] = (32, 64, 128),
        groups: int = 8,
        pool: str = "spatial_softmax",
        keypoints: int = 32,
    ) -> None:
        super().__init__()
        _check_positive("ImageEncoder in_channels", in_channels)
        _check_positive("ImageEncoder groups", groups)
        widths = [_check_positive("ImageEncoder widths", w) for w in widths]
        if not widths or any(w % groups for w in widths):
            raise ValueError(
                f"ImageEncoder: widths must be multiples of groups={groups}, got {widths}"
            )
        self.in_channels = in_channels
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, widths[0], 3, 2, 1, bias=False),
            nn.GroupNorm(groups, widths[0]),
            nn.ReLU(inplace=True),
        )
        blocks = []
        for a, b in zip([widths[0], *widths[:-1]], widths, strict=True):
            blocks.append(_ResBlock2d(a, b, 2, groups))
        self.blocks = nn.Sequential(*blocks)
        self.head = _Head(widths[-1], out_dim, pool, keypoints)
        self.out_dim = out_dim

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.blocks(self.stem(x)))


def _group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with 16 channels per group, Chi et al.'s replacement for ResNet's BatchNorm
    (a module-level function, not a lambda, so that models pickle)."""
    return nn.GroupNorm(channels // 16, channels)


def _torchvision_resnet18() -> Callable[..., nn.Module]:
    """torchvision's ``resnet18`` builder, imported only when a ResNet encoder is built."""
    try:
        import torchvision
    except ModuleNotFoundError as error:
        if error.name != "torchvision":  # torchvision is there, something it needs is not
            raise _broken_torchvision(error) from error
        raise ImportError(
            "the ResNet-18 image encoder needs torchvision, which is not installed: " + VISION_EXTRA
        ) from error
    except Exception as error:  # an install that does not load beside this torch
        raise _broken_torchvision(error) from error
    return torchvision.models.resnet18


def _broken_torchvision(error: BaseException) -> ImportError:
    try:
        installed = importlib.metadata.version("torchvision")
    except importlib.metadata.PackageNotFoundError:
        installed = "(version unknown)"
    return ImportError(
        f"torchvision {installed} is installed but does not import beside torch "
        f"{torch.__version__}: {type(error).__name__}: {error}. torchvision's compiled "
        f"operators must come from the build of the torch they run with (PyPI's torchvision "
        f"links the CUDA torch, so it fails beside a CPU-only torch such as 2.13.0+cpu). "
        f"Install a matching pair, e.g. pip install torch==2.14.1 torchvision==0.29.1 "
        f"(CUDA builds, they run on the CPU too), or the CPU builds of both from PyTorch's "
        f"own index; then {VISION_EXTRA}."
    )


class ResNet18Encoder(nn.Module):
    """torchvision's ResNet-18 (``weights=None``: random initialisation, nothing downloaded),
    with GroupNorm (16 channels per group) in place of every BatchNorm, its average pool and
    classifier dropped, then ``pool`` (``"spatial_softmax"`` as Chi et al., or ``"avg"``) and
    a linear map to ``out_dim``. Needs the ``vision`` extra (``pip install
    "drift-mvs[vision]"``). The trunk downsamples by 32: a 76x76 or 84x84 crop gives a 3x3
    feature map of 512 channels.
    """

    def __init__(
        self,
        in_channels: int = 3,
        out_dim: int = 64,
        pool: str = "spatial_softmax",
        keypoints: int = 32,
    ) -> None:
        super().__init__()
        _check_positive("ResNet18Encoder in_channels", in_channels)
        resnet = _torchvision_resnet18()(weights=None, norm_layer=_group_norm)
        if in_channels != 3:
            resnet.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
            nn.init.kaiming_normal_(resnet.conv1.weight, mode="fan_out", nonlinearity="relu")
        self.in_channels = in_channels
        self.trunk = nn.Sequential(
            resnet.conv1,
            resnet.bn1,
            resnet.relu,
            resnet.maxpool,
            resnet.layer1,
            resnet.layer2,
            resnet.layer3,
            resnet.layer4,
        )
        self.head = _Head(512, out_dim, pool, keypoints)
        self.out_dim = out_dim

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.trunk(x))


class ObservationEncoder(nn.Module):
    """Encodes a dict of observation histories into one feature vector per sample.

    ``obs_shapes`` maps keys to per-frame shapes: ``(D,)`` for a state vector, ``(C, H, W)``
    for an image. ``forward(obs, generator=None)`` takes ``{key: (B, obs_horizon, *shape)}``
    (already normalised) and returns ``(B, obs_horizon * feature_dim)``.

    Images: with ``crop_shape`` (height, width) every frame is cropped before its encoder,
    at a random position drawn with ``generator`` in training mode and at the centre in
    evaluation mode (:class:`~drift_policy.diffusion.augment.RandomCrop`). ``image_encoder``
    is ``"cnn"`` (:class:`ImageEncoder` with ``image_widths``) or ``"resnet18"``
    (:class:`ResNet18Encoder`); ``image_pool`` and ``image_keypoints`` choose their pooling.
    """

    def __init__(
        self,
        obs_shapes: Mapping[str, Sequence[int]],
        obs_horizon: int,
        state_feature_dim: int | None = None,
        image_feature_dim: int = 64,
        state_hidden: Sequence[int] = (256,),
        image_widths: Sequence[int] = (32, 64, 128),
        image_encoder: str = "cnn",
        image_pool: str = "spatial_softmax",
        image_keypoints: int = 32,
        crop_shape: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if not obs_shapes:
            raise ValueError("ObservationEncoder: obs_shapes is empty")
        if image_encoder not in IMAGE_ENCODERS:
            raise ValueError(
                f"ObservationEncoder: image_encoder must be one of {IMAGE_ENCODERS}, "
                f"got {image_encoder!r}"
            )
        self.obs_shapes = {k: tuple(int(d) for d in v) for k, v in obs_shapes.items()}
        self.obs_horizon = _check_positive("ObservationEncoder obs_horizon", obs_horizon)
        self.crop_shape = None if crop_shape is None else crop_size(tuple(crop_shape))
        self.encoders = nn.ModuleDict()
        self.crops = nn.ModuleDict()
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
                if self.crop_shape is not None:
                    if self.crop_shape[0] > shape[1] or self.crop_shape[1] > shape[2]:
                        raise ValueError(
                            f"ObservationEncoder: crop_shape {self.crop_shape} exceeds image "
                            f"{key!r} of shape {shape}"
                        )
                    self.crops[key] = RandomCrop(self.crop_shape)
                if image_encoder == "cnn":
                    self.encoders[key] = ImageEncoder(
                        shape[0],
                        image_feature_dim,
                        image_widths,
                        pool=image_pool,
                        keypoints=image_keypoints,
                    )
                else:
                    self.encoders[key] = ResNet18Encoder(
                        shape[0], image_feature_dim, pool=image_pool, keypoints=image_keypoints
                    )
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

    def forward(
        self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> Tensor:
        batch = self.check(obs)
        features = []
        for key in self.obs_shapes:
            value = obs[key]
            if key in self.crops:
                value = self.crops[key](value, generator)
            frames = value.reshape(batch * self.obs_horizon, *value.shape[2:])
            features.append(self.encoders[key](frames).reshape(batch, self.obs_horizon, -1))
        return torch.cat(features, dim=-1).reshape(batch, -1)
