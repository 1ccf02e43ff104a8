"""The exceptions drift_envs raises, under one base class.

Bad input raises subclasses of ``ValueError`` as well, so code that catches ``ValueError``
keeps working; simulator trouble raises a ``RuntimeError`` subclass.
"""

from __future__ import annotations


class DriftEnvError(Exception):
    """Base class of every error raised by drift_envs."""


class InvalidArgumentError(DriftEnvError, ValueError):
    """A constructor keyword or function argument has an unusable value."""


class UnknownKeywordError(InvalidArgumentError, TypeError):
    """An environment was given a keyword argument it does not take (``gym.make(id, foo=1)``).

    A ``TypeError`` as well, like any unexpected keyword argument in Python.
    """


class InvalidActionError(DriftEnvError, ValueError):
    """An action passed to ``step`` has the wrong shape or type, or is not finite."""


class MissingDependencyError(DriftEnvError, ImportError):
    """An optional dependency (an extra of the package) is needed but not installed."""


class SimulationUnstableError(DriftEnvError, RuntimeError):
    """MuJoCo raised a warning (diverging accelerations, full contact buffer, ...).

    The environment is left as it was when the problem was detected and refuses further
    steps until ``reset`` is called: nothing is reset silently.
    """


class RenderingUnavailableError(DriftEnvError, RuntimeError):
    """MuJoCo cannot render here: it loaded an OpenGL backend that needs a display, on a
    machine without one (typically: ``mujoco`` imported before ``drift_envs``)."""


class AssetNotFoundError(DriftEnvError, FileNotFoundError):
    """The MJCF asset folder could not be found next to the package or in the repository."""


class DatasetError(DriftEnvError, RuntimeError):
    """A demonstration dataset is missing, locked by another writer, or not one of ours."""
