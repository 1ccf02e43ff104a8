"""The reference diffusion policy (Chi et al. style) used by the examples and benchmarks.

The rank-modulation adapter does not depend on anything here. :class:`EMA` is
:class:`drift_policy.ema.EMA`, the weight-space average the policy is evaluated with.
"""

try:
    import diffusers  # noqa: F401
except ImportError as error:
    raise ImportError(
        "drift_policy.diffusion needs diffusers (its noise schedulers), which is not installed: "
        'pip install "drift-mvs[policy]"'
    ) from error

from drift_policy.diffusion.encoders import ImageEncoder, ObservationEncoder, StateEncoder
from drift_policy.diffusion.normalizer import RangeNormalizer, normalize_image
from drift_policy.diffusion.policy import DiffusionPolicy, PolicyConfig
from drift_policy.diffusion.unet import ConditionalUnet1D
from drift_policy.ema import EMA

__all__ = [
    "EMA",
    "ConditionalUnet1D",
    "DiffusionPolicy",
    "ImageEncoder",
    "ObservationEncoder",
    "PolicyConfig",
    "RangeNormalizer",
    "StateEncoder",
    "normalize_image",
]
