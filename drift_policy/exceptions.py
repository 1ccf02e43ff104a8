"""The exceptions of drift_policy.

Every error raised on bad input derives from :class:`DriftPolicyError`, so callers can catch
the package's errors in one place. Subclasses that describe a wrong value are also
``ValueError``, those that describe a wrong type or an unsupported kind of module are also
``TypeError``, so code that expects the built-in exceptions keeps working. Messages name the
module path (``"down_modules.0.blocks.1"``) and the offending value.
"""

from __future__ import annotations


class DriftPolicyError(Exception):
    """Base class of every error raised by drift_policy."""


class InvalidRankError(DriftPolicyError, ValueError):
    """A rank that is not an integer, is below 1, or is above every layer's maximum rank."""


class NoModulatedLayerError(DriftPolicyError, ValueError):
    """A model holds no layer that could be (or has been) rank-modulated or LoRA-adapted."""


class AlreadyModulatedError(DriftPolicyError, ValueError):
    """`modulate` or `inject_lora` was called on a model that already holds adapted layers."""


class UnsupportedLayerError(DriftPolicyError, TypeError):
    """A layer type or layer setting that the adapter cannot reproduce exactly."""


class ExcludePatternError(DriftPolicyError, ValueError):
    """An ``exclude`` entry that matches no module of the model (it would silently do nothing)."""


class OptimizerStateError(DriftPolicyError, ValueError):
    """Optimizer state that cannot be carried across a rank change (unknown state entries)."""


class ScheduleError(DriftPolicyError, ValueError):
    """A rank schedule with inconsistent arguments (r_min > r_max, no epochs, bad tau)."""


class PolicyInputError(DriftPolicyError, ValueError):
    """Bad input to the reference diffusion policy: wrong shapes, missing keys, NaN values."""


class CheckpointError(DriftPolicyError, ValueError):
    """A checkpoint file that is not loaded: it holds objects other than tensors and plain
    containers (loading them could run code)."""


class StaleWrapperError(DriftPolicyError, RuntimeError):
    """A DistributedDataParallel wrapper used after the trainable tensors it registered were
    replaced (a rank change, LoRA injection or merge); see :mod:`drift_policy.distributed`."""


class DriftPolicyWarning(UserWarning):
    """Something that works but is probably not what was meant (e.g. a rank change without
    ``optimizer=`` while the model's tensors are trainable)."""
