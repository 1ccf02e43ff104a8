"""Gymnasium environments for manipulation with viewpoint selection (MVS).

Importing this package registers the environments; ``gym.make("drift_envs:DriftMVS-PickPlace-v0")``
imports it for you.
"""

from drift_envs._headless import choose_headless_gl

choose_headless_gl()  # must run before anything imports mujoco

__version__ = "0.1.0"
