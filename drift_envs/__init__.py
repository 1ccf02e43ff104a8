"""Gymnasium environments for manipulation with viewpoint selection (MVS).

Importing this package registers the environments; ``gym.make("drift_envs:DriftMVS-PickPlace-v0")``
imports it for you.
"""

from drift_envs._headless import choose_headless_gl

choose_headless_gl()  # must run before anything imports mujoco

import gymnasium as _gym  # noqa: E402

from drift_envs.errors import (  # noqa: E402
    DriftEnvError,
    InvalidActionError,
    InvalidArgumentError,
    SimulationUnstableError,
)
from drift_envs.experts import make_expert  # noqa: E402

__version__ = "0.2.0"

MAX_EPISODE_STEPS = 500

ENV_IDS = ("DriftMVS-PickPlace-v0", "DriftMVS-Microwave-v0", "DriftMVS-Occluded-v0")
#: Short task names (as the example scripts take them) and their env ids.
TASKS = {
    "pick_place": "DriftMVS-PickPlace-v0",
    "microwave": "DriftMVS-Microwave-v0",
    "occluded": "DriftMVS-Occluded-v0",
}

_gym.register(
    id="DriftMVS-PickPlace-v0",
    entry_point="drift_envs.tasks.pick_place:PickPlaceEnv",
    max_episode_steps=MAX_EPISODE_STEPS,
)
_gym.register(
    id="DriftMVS-Microwave-v0",
    entry_point="drift_envs.tasks.microwave:MicrowaveEnv",
    max_episode_steps=MAX_EPISODE_STEPS,
)
_gym.register(
    id="DriftMVS-Occluded-v0",
    entry_point="drift_envs.tasks.occluded:OccludedEnv",
    max_episode_steps=MAX_EPISODE_STEPS,
)

__all__ = [
    "ENV_IDS",
    "MAX_EPISODE_STEPS",
    "TASKS",
    "DriftEnvError",
    "InvalidActionError",
    "InvalidArgumentError",
    "SimulationUnstableError",
    "make_expert",
]
