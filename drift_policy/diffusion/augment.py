"""Random-crop augmentation of image observations, after Chi et al.'s diffusion policy.

At training time every image is cropped at a random position to ``size``; at inference it is
cropped at the centre, so the network always sees ``size`` images and the inference view is
the average training view. The crop positions are drawn per image: for a batch of observation
histories ``(B, T, C, H, W)`` each of the ``B * T`` frames gets its own position, as in Chi et
al.'s code (it flattens batch and history into one image batch before its crop randomiser), so
the two frames of one sample are generally cropped differently. Crop positions come from the
``generator`` passed in (the training step's), so a seeded run draws the same crops again.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from drift_policy.exceptions import PolicyInputError


def crop_size(size: Sequence[int] | int) -> tuple[int, int]:
    """``size`` as ``(height, width)`` of positive ints (an int means a square)."""
    pair = (size, size) if isinstance(size, int) and not isinstance(size, bool) else size
    try:
        height, width = pair  # type: ignore[misc]
    except (TypeError, ValueError):
        raise ValueError(f"crop size must be an int or (height, width), got {size!r}") from None
    for value in (height, width):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"crop size must hold positive ints, got {size!r}")
    return height, width


def _check_images(images: Tensor, size: tuple[int, int]) -> None:
    if not isinstance(images, Tensor) or images.dim() < 3:
        got = tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__
        raise PolicyInputError(f"crop: images must be (..., C, H, W), got {got}")
    height, width = images.shape[-2:]
    if size[0] > height or size[1] > width:
        raise PolicyInputError(
            f"crop: size {size} is larger than the images' (H, W) = {(height, width)}"
        )


def center_crop(images: Tensor, size: Sequence[int] | int) -> Tensor:
    """The centre ``size`` window of every image of ``images`` (..., C, H, W); a view."""
    h, w = crop_size(size)
    _check_images(images, (h, w))
    top = (images.shape[-2] - h) // 2
    left = (images.shape[-1] - w) // 2
    return images[..., top : top + h, left : left + w]


def random_crop(
    images: Tensor, size: Sequence[int] | int, generator: torch.Generator | None = None
) -> Tensor:
    """Each image of ``images`` (..., C, H, W) cropped to ``size`` at its own uniformly drawn
    position (every position that keeps the window inside the image is equally likely).

    The positions are drawn with ``generator`` (torch's default generator when None), on the
    generator's device. Returns a new tensor of the input's dtype: (..., C, h, w).
    """
    h, w = crop_size(size)
    _check_images(images, (h, w))
    lead, (channels, height, width) = images.shape[:-3], images.shape[-3:]
    flat = images.reshape(-1, channels, height, width)
    count = flat.shape[0]
    if count == 0:
        return flat[..., :h, :w].reshape(*lead, channels, h, w)
    device = generator.device if generator is not None else flat.device
    top = torch.randint(0, height - h + 1, (count,), generator=generator, device=device)
    left = torch.randint(0, width - w + 1, (count,), generator=generator, device=device)
    # One slice per image, then one copy: on the CPU 5x faster than a gather with index
    # tensors (measured on 128 uint8 96x96 frames: 2.2 ms against 11 ms).
    crops = [
        image[:, t : t + h, s : s + w]
        for image, t, s in zip(flat, top.tolist(), left.tolist(), strict=True)
    ]
    return torch.stack(crops).reshape(*lead, channels, h, w)


class RandomCrop(nn.Module):
    """Random crops in training mode, the centre crop in evaluation mode (``model.eval()``).

    ``forward(images, generator=None)`` on (..., C, H, W) images; ``size`` is (height, width)
    or an int. Holds no parameters, so it changes no state dict.
    """

    def __init__(self, size: Sequence[int] | int) -> None:
        super().__init__()
        self.size = crop_size(size)

    def forward(self, images: Tensor, generator: torch.Generator | None = None) -> Tensor:
        if self.training:
            return random_crop(images, self.size, generator)
        return center_crop(images, self.size)

    def extra_repr(self) -> str:
        return f"size={self.size}"
