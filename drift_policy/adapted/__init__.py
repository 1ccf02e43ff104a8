"""What rank modulation and LoRA share: a layer's settings and matrix view (:class:`LayerSpec`),
the base class of adapted layers, the record of replaced tensors, frozen-weight layer calls, and
the selection of the layers to adapt. A leaf of the package: it imports neither adapter."""

from drift_policy.adapted.layer import AdaptedLayer, Replacement, check_rank
from drift_policy.adapted.select import layers_of, replace_modules, require_layers, select_targets
from drift_policy.adapted.spec import SUPPORTED_TYPES, LayerSpec

__all__ = [
    "SUPPORTED_TYPES",
    "AdaptedLayer",
    "LayerSpec",
    "Replacement",
    "check_rank",
    "layers_of",
    "replace_modules",
    "require_layers",
    "select_targets",
]
