"""Scripted experts: closed-loop controllers that read the simulator at every call."""

from __future__ import annotations

import gymnasium as gym

from drift_envs.errors import InvalidArgumentError
from drift_envs.tasks.base import Expert


def make_expert(env: gym.Env) -> Expert:
    """The scripted expert of ``env``'s task, acting in ``env``'s action space.

    ``env`` may be wrapped (as ``gym.make`` returns it). The expert reads the simulator state
    at every :meth:`act` call, so it can take over from any state (a learner's, a perturbed
    one); :meth:`reset` clears its memory and should follow each ``env.reset``.
    """
    from drift_envs.mvs_env import MVSEnv

    base = env.unwrapped
    if not isinstance(base, MVSEnv):
        raise InvalidArgumentError(
            f"make_expert needs a drift_envs MVS environment, got {type(base).__name__}"
        )
    return base.task.make_expert(base)
