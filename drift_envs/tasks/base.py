"""What a task supplies to the task-agnostic :class:`drift_envs.mvs_env.MVSEnv`.

A task knows its scene, its objects and its goal; it does not know the environment class
that runs it, nor its scripted expert (the experts are looked up by task in
:mod:`drift_envs.experts`).
"""

from __future__ import annotations

import abc

import mujoco
import numpy as np

from drift_envs.ik.targets import IKTargets
from drift_envs.scene import RailPlacement

# Preferred arm posture (the xArm7's usual "ready" pose, tool pointing down in front of the
# base), used for both arms by the IK's posture task; rails centred.
READY_ARM = (0.0, -0.247, 0.0, 0.909, 0.0, 1.156, 0.0)
READY_POSTURE = np.array([0.0, 0.0, *READY_ARM, *READY_ARM])
READY_POSTURE.setflags(write=False)


class Task(abc.ABC):
    """Scene content, reset sampling, success and state of one MVS task.

    The environment builds the scene from :attr:`scene_xml`, calls :meth:`bind` once the
    simulation model is compiled, then per episode :meth:`reset` (after the robot is in its
    start pose) and per step :meth:`is_success`, :meth:`dense_reward` and
    :meth:`environment_state`. A task object belongs to one environment.
    """

    #: Where the rails stand; a counter task raises them.
    rails: RailPlacement = RailPlacement()
    #: Asset file of the task's scene: includes ``scene.xml`` and adds furniture and objects.
    scene_xml: str = ""
    #: Bodies left out of the IK model (movable objects the gripper must touch).
    ik_excluded_bodies: tuple[str, ...] = ()
    #: Length of :meth:`environment_state`.
    environment_state_size: int = 0
    #: The goal in words, for datasets and language-conditioned policies (LeRobot's "task").
    instruction: str = ""
    #: Geoms of the object to grasp, counted in ``info["object_pixels"]``.
    object_geoms: tuple[str, ...] = ()
    #: Geoms of the place the object must reach or the part that must move, counted in
    #: ``info["target_pixels"]``.
    target_geoms: tuple[str, ...] = ()

    @property
    def posture(self) -> np.ndarray:
        """Preferred robot joint vector (16,) for the IK's posture task."""
        return READY_POSTURE.copy()

    @abc.abstractmethod
    def start_targets(self) -> IKTargets:
        """Where both arms start each episode (solved by IK once, when the env is built)."""

    @abc.abstractmethod
    def bind(self, model: mujoco.MjModel) -> None:
        """Resolve names to ids in the compiled simulation model."""

    @abc.abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Place the objects for a new episode, drawing only from ``rng``."""

    @abc.abstractmethod
    def environment_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Object poses a state-based policy needs, shape (environment_state_size,)."""

    @abc.abstractmethod
    def is_success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Whether the episode's goal is reached."""

    @abc.abstractmethod
    def dense_reward(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        """Shaped reward in [0, 1) for ``reward_type="dense"`` (success gives 1.0)."""
