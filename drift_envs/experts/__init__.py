"""Scripted experts: closed-loop controllers that read the simulator at every call.

Experts are looked up by task: :data:`EXPERTS` maps each task class to its expert class (a
task subclass gets its parent's expert). Tasks do not know their experts.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import gymnasium as gym

from drift_envs.errors import InvalidArgumentError
from drift_envs.experts.base import Expert, ScriptedExpert
from drift_envs.experts.microwave import MicrowaveExpert
from drift_envs.experts.occluded import OccludedExpert
from drift_envs.experts.pick_place import PickPlaceExpert
from drift_envs.mvs_env import MVSEnv
from drift_envs.tasks.base import Task
from drift_envs.tasks.microwave import MicrowaveTask
from drift_envs.tasks.occluded import OccludedTask
from drift_envs.tasks.pick_place import PickPlaceTask

#: The scripted expert of each task.
EXPERTS: Mapping[type[Task], type[ScriptedExpert]] = MappingProxyType(
    {PickPlaceTask: PickPlaceExpert, MicrowaveTask: MicrowaveExpert, OccludedTask: OccludedExpert}
)

__all__ = ["EXPERTS", "Expert", "ScriptedExpert", "make_expert"]


def make_expert(env: gym.Env) -> Expert:
    """The scripted expert of ``env``'s task, acting in ``env``'s action space.

    ``env`` may be wrapped (as ``gym.make`` returns it). The expert reads the simulator state
    at every :meth:`act` call, so it can act from any state (a learner's, a perturbed one);
    :meth:`reset` clears its memory and should follow each ``env.reset``.
    """
    base = env.unwrapped
    if not isinstance(base, MVSEnv):
        raise InvalidArgumentError(
            f"make_expert needs a drift_envs MVS environment, got {type(base).__name__}"
        )
    for task_class in type(base.task).__mro__:
        if task_class in EXPERTS:
            return EXPERTS[task_class](base)
    raise InvalidArgumentError(f"no scripted expert for the task {type(base.task).__name__}")
