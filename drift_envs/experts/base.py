"""What the scripted experts share: the grasp state machine, its constants, and commanded poses
that advance at bounded speed from wherever the robot is.

Every :meth:`ScriptedExpert.act` reads the simulator and picks one of four phases:

- **hold**: both finger pads touch the task's object: the task's move while holding it (carry
  the cube, pull the handle);
- **close**: at the grasp pose with the fingers open, or already closing: close on the object
  for up to :data:`CLOSE_STEPS` steps;
- **failed grasp**: the fingers closed for that long without holding the object: the task's
  way to start again;
- **approach**: anything else: the task's way to the grasp pose.

So an expert can act from any state (a learner's, a perturbed one): it needs no history. Its
only memory is the commanded TCP and camera positions and orientation, which move towards
their goals at bounded speed, and the count of closing steps. When the arm is far from the
commanded pose (a learner acted, something pushed it) the commanded pose is *re-synced* to
the measured one.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from drift_envs import scene
from drift_envs.action_spaces import ExpertCommand
from drift_envs.experts.contacts import PadContacts

if TYPE_CHECKING:
    from drift_envs.mvs_env import MVSEnv

OPEN = scene.OPENING_RANGE[1]
CLOSED = 0.0
OPEN_ENOUGH = 0.9 * OPEN  # fingers this far open count as open (pressing on something slows them)
SPEED = 0.005  # m per control step (0.25 m/s): the TCP's and the camera's speed
FINE_SPEED = 0.003  # m per step close to the object
TURN_SPEED = 0.05  # rad per step (2.5 rad/s)
CLOSE_STEPS = 12  # steps the fingers get to close before a grasp is judged to have failed
# The commanded pose is re-synced to the measured one when they are this far apart.
RESYNC_DISTANCE = 0.05  # m (TCP position)
RESYNC_ANGLE = 0.3  # rad (TCP orientation)


class Expert(Protocol):
    """A scripted teacher: reads the simulator, returns an action in the env's action space."""

    def reset(self) -> None: ...

    def act(self) -> np.ndarray: ...


@dataclass(frozen=True)
class Move:
    """Where one step heads: the TCP's goal and speed (m per step), the orientation goal (in
    the expert's own representation) and the opening."""

    goal: np.ndarray
    orientation: Any
    opening: float
    speed: float


def step_towards(current: np.ndarray, goal: np.ndarray, max_step: float) -> np.ndarray:
    """``current`` moved straight towards ``goal`` by at most ``max_step`` (a commanded
    position advancing at bounded speed)."""
    step = np.asarray(goal, dtype=float) - current
    dist = float(np.linalg.norm(step))
    return current + (step if dist <= max_step else step * (max_step / dist))


class ScriptedExpert(abc.ABC):
    """Base of the closed-loop experts: the grasp state machine (see the module docstring).

    A subclass names the object to grasp and the camera's goal, and supplies the task's
    moves: :meth:`_grasp_pose`, :meth:`_at_grasp`, :meth:`_hold`, :meth:`_approach` (and
    :meth:`_after_failed_grasp`), and its orientation control (:meth:`_resync_orientation`,
    :meth:`_turn`).
    """

    #: Where the camera goes (world frame, m), at :attr:`camera_speed`.
    camera_goal: ClassVar[np.ndarray]
    #: How far the commanded camera position moves per step (m).
    camera_speed: ClassVar[float] = SPEED

    def __init__(self, env: MVSEnv):
        self.env = env
        self.task = env.task
        self._contacts = PadContacts(env)
        self._encode = env.actions.encoder(env)
        self.reset()

    # ---------------------------------------------------------------------- interface

    @property
    @abc.abstractmethod
    def object_geom(self) -> int:
        """The geom the fingers close on."""

    def reset(self) -> None:
        """Forget everything: the next :meth:`act` starts from the measured state."""
        self._target: np.ndarray | None = None  # commanded TCP position
        self._camera: np.ndarray | None = None  # commanded camera position
        self._closing = 0  # steps the fingers have been closing on the object
        self._encode.reset()

    def holding(self) -> bool:
        """Both finger pads touch the object."""
        return self._contacts.both(self.object_geom)

    def act(self) -> np.ndarray:
        """The action for the env's current state."""
        tcp, tcp_rot = self.env.tcp_pose()
        self._resync(tcp, tcp_rot)
        if self.holding():
            self._closing = 0
            move = self._hold(tcp, tcp_rot)
        elif self._closing > 0 or (self._at_grasp(tcp, tcp_rot) and self._fingers_open()):
            self._closing += 1
            if self._closing <= CLOSE_STEPS:
                goal, orientation = self._grasp_pose()
                move = Move(goal, orientation, CLOSED, FINE_SPEED)
            else:
                self._closing = 0
                move = self._after_failed_grasp(tcp, tcp_rot)
        else:
            move = self._approach(tcp, tcp_rot)
        return self._command(move)

    # ---------------------------------------------------------------- the task's moves

    @abc.abstractmethod
    def _grasp_pose(self) -> tuple[np.ndarray, Any]:
        """Where the TCP closes on the object: position and orientation goal."""

    @abc.abstractmethod
    def _at_grasp(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> bool:
        """Whether the measured TCP is at the grasp pose (close when the fingers are open)."""

    @abc.abstractmethod
    def _hold(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> Move:
        """The move while both pads hold the object."""

    @abc.abstractmethod
    def _approach(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> Move:
        """The move towards the grasp pose, from anywhere."""

    def _after_failed_grasp(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> Move:
        """The move after the fingers closed on nothing: by default, approach again."""
        return self._approach(tcp, tcp_rot)

    def _camera_goal(self) -> np.ndarray:
        """Where the camera heads this step: by default the fixed :attr:`camera_goal`."""
        return self.camera_goal

    @abc.abstractmethod
    def _resync_orientation(self, tcp_rot: np.ndarray) -> None:
        """Start the commanded orientation at the measured one when it is unset or more than
        :data:`RESYNC_ANGLE` away."""

    @abc.abstractmethod
    def _turn(self, orientation: Any) -> np.ndarray:
        """Turn the commanded orientation towards ``orientation`` by at most
        :data:`TURN_SPEED`; return it as the action's Euler angles."""

    # -------------------------------------------------------------------------- inside

    def _fingers_open(self) -> bool:
        return self.env.opening() > OPEN_ENOUGH

    def _resync(self, tcp: np.ndarray, tcp_rot: np.ndarray) -> None:
        """Re-sync the commanded poses to the measured ones (first call, or after the arm
        went elsewhere than commanded: a learner acted, something pushed it)."""
        if self._target is None or np.linalg.norm(self._target - tcp) > RESYNC_DISTANCE:
            self._target = tcp.copy()
        if self._camera is None:
            self._camera = self.env.camera_pose()[0]
        self._resync_orientation(tcp_rot)

    def _command(self, move: Move) -> np.ndarray:
        """Advance the commanded poses towards the move's goals; the action that asks for
        them."""
        assert self._target is not None and self._camera is not None
        self._target = step_towards(self._target, move.goal, move.speed)
        self._camera = step_towards(self._camera, self._camera_goal(), self.camera_speed)
        euler = self._turn(move.orientation)
        command = ExpertCommand(self._target.copy(), euler, self._camera.copy(), move.opening)
        return self._encode(command)
