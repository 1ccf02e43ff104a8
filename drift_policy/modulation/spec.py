"""Moved to :mod:`drift_policy.adapted.spec` (shared with LoRA); this name keeps old imports
working."""

from drift_policy.adapted.spec import SUPPORTED_TYPES, LayerKind, LayerSpec

__all__ = ["SUPPORTED_TYPES", "LayerKind", "LayerSpec"]
