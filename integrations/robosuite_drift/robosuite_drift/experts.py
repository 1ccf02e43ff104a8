"""Scripted experts for Lift and Can: closed-loop state machines that read the simulator at every
call, so they act from any state (a learner's, a half-finished grasp, a dropped object).

Both grasp from above: move above the object (the gripper open, turned to the cube's faces on
Lift), descend until the grip site is level with the grasp point, close, and wait until both
finger pads touch the object; a grasp that fails (the fingers closed on nothing) opens and
starts over. Lift then raises the cube; Can carries the can above the goal bin's quarter for
its class, lowers it and opens, then rises clear of it (robosuite counts the can as placed
only once the gripper is away). Each phase is chosen anew from the state at every call; the
only memory is how long the gripper has been closing, which :meth:`ScriptedExpert.reset`
clears.

The actions are the environment's (:mod:`robosuite_drift.env`): absolute targets, each a
short step (:data:`FAST` or :data:`SLOW` metres) from the grip site toward the phase's
waypoint, so that an expert action and a learner's compare as motions of similar size.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from robosuite_drift import rotations
from robosuite_drift.env import RobosuiteEnv

FAST = 0.03  # metres per step toward a waypoint in free space
SLOW = 0.015  # metres per step near the object
OPEN, CLOSE = -1.0, 1.0
CLOSE_STEPS = 6  # steps of closing before a grasp is judged
OPEN_ENOUGH = 0.06  # finger opening (m) from which the gripper may descend over the object
REACHED = 0.01  # metres: a waypoint this close is reached


def _toward(position: np.ndarray, waypoint: np.ndarray, speed: float) -> np.ndarray:
    """A target at most ``speed`` metres from ``position`` on the way to ``waypoint``."""
    offset = waypoint - position
    distance = float(np.linalg.norm(offset))
    return waypoint if distance <= speed else position + offset * (speed / distance)


class ScriptedExpert:
    """What both experts share: the grasp from above (:meth:`pick`), its one memory and the
    action format. ``env`` is a :class:`robosuite_drift.env.RobosuiteEnv` (or a wrapper of
    one, as ``gym.make`` returns it)."""

    #: Height of the grip site above the object's origin when it closes.
    grasp_height = 0.0
    #: Height above the grasp point from which it descends.
    approach_height = 0.08

    def __init__(self, env: gym.Env) -> None:
        base = env.unwrapped
        if not isinstance(base, RobosuiteEnv):
            raise TypeError(
                f"{type(self).__name__} needs a robosuite_drift environment, got "
                f"{type(base).__name__}"
            )
        self.env = base
        self.closing = 0

    def reset(self) -> None:
        """Forget the grasp in progress (call after every ``env.reset``)."""
        self.closing = 0

    def act(self) -> np.ndarray:
        """The action for the current state (the task's experts define it)."""
        raise NotImplementedError

    def yaw(self, object_quat: np.ndarray) -> float:
        """The gripper's turn about the vertical for a grasp (0: as it starts)."""
        return 0.0

    def action(self, target: np.ndarray, quat: np.ndarray, gripper: float) -> np.ndarray:
        return np.concatenate([target, quat, [gripper]]).astype(np.float32)

    def pick(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The next target, orientation and gripper command of the grasp, or None once the
        object is held (both pads touch it after the gripper closed)."""
        env = self.env
        position, _ = env.eef_pose()
        obj, obj_quat = env.object_pose()
        quat = rotations.gripper_down(self.yaw(obj_quat))
        grasp = obj + np.array([0.0, 0.0, self.grasp_height])
        above = grasp + np.array([0.0, 0.0, self.approach_height])
        level = abs(position[2] - grasp[2]) < REACHED
        centred = float(np.linalg.norm(position[:2] - grasp[:2])) < REACHED
        if self.closing:
            if not (centred and abs(position[2] - grasp[2]) < 2 * REACHED):
                self.closing = 0  # pushed away while closing: start over
            elif env.is_grasping() and self.closing >= CLOSE_STEPS:
                return None
            elif self.closing >= 3 * CLOSE_STEPS:  # closed on nothing
                self.closing = 0
                return self._rise(position, above[2], quat)
            else:
                self.closing += 1
                return position, quat, CLOSE
        if env.is_grasping() and env.opening() < OPEN_ENOUGH:
            return None  # held already (the learner grasped it)
        if not centred or env.opening() < OPEN_ENOUGH:
            if position[2] < above[2] - REACHED and not centred:
                return self._rise(position, above[2], quat)  # clear the object first
            return _toward(position, above, FAST), quat, OPEN
        if not level:
            return _toward(position, grasp, SLOW), quat, OPEN
        self.closing = 1
        return position, quat, CLOSE

    def _rise(
        self, position: np.ndarray, height: float, quat: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float]:
        waypoint = np.array([position[0], position[1], height])
        return _toward(position, waypoint, FAST), quat, OPEN


class LiftExpert(ScriptedExpert):
    """Grasp the cube with the fingers across two of its faces, then raise it."""

    lift_height = 0.15  # metres above the table: well over robosuite's 4 cm

    def yaw(self, object_quat: np.ndarray) -> float:
        """The cube's heading folded into a quarter turn (its faces repeat every 90
        degrees): the smallest turn that puts the fingers across two faces."""
        quarter = np.pi / 2
        return float((rotations.yaw_of(object_quat) + quarter / 2) % quarter - quarter / 2)

    def act(self) -> np.ndarray:
        step = self.pick()
        if step is not None:
            return self.action(*step)
        env = self.env
        position, _ = env.eef_pose()
        quat = rotations.gripper_down(self.yaw(env.object_pose()[1]))
        waypoint = np.array([position[0], position[1], env.table_height() + self.lift_height])
        return self.action(_toward(position, waypoint, FAST), quat, CLOSE)


class CanExpert(ScriptedExpert):
    """Grasp the can near its top, carry it above its quarter of the goal bin, lower it and
    let go, then rise away from it."""

    grasp_height = 0.0  # the can's origin is 4 cm below its top
    carry_height = 1.0  # the grip site's height on the way: the can clears the bins' walls
    release_height = 0.88  # the can's origin 2 cm above where it rests on the goal bin's floor
    clear_height = 1.0  # where it goes once the can is placed
    bin_top = 0.9  # robosuite counts the can's origin as in the bin below this height
    margin = 0.05  # how far inside its quarter the can is let go (the can's radius is 2.5 cm)

    def yaw(self, object_quat: np.ndarray) -> float:
        """Upright, the can is round: no turn. Fallen over, the fingers close across it:
        the turn that points them at right angles to its axis, within a quarter turn."""
        axis = rotations.axis_of(object_quat, 2)
        if abs(axis[2]) > np.cos(np.pi / 4):
            return 0.0
        half = np.pi
        return float((np.arctan2(axis[1], axis[0]) + half / 2) % half - half / 2)

    def act(self) -> np.ndarray:
        env = self.env
        position, _ = env.eef_pose()
        obj, obj_quat = env.object_pose()
        quat = rotations.gripper_down(self.yaw(obj_quat))
        target = self.drop_point()
        if env.is_success() or (self._in_quarter(obj) and not env.is_grasping()):
            self.closing = 0
            return self.action(self._clear(position, obj), quat, OPEN)
        step = self.pick()
        if step is not None:
            return self.action(*step)
        # Steer the can, not the hand: it may sit off-centre between the fingers.
        goal = target[:2] + position[:2] - obj[:2]
        if float(np.linalg.norm(obj[:2] - target[:2])) > 2 * REACHED:
            if position[2] < self.carry_height - 2 * REACHED:
                waypoint = np.array([position[0], position[1], self.carry_height])
            else:
                waypoint = np.array([goal[0], goal[1], self.carry_height])
            return self.action(_toward(position, waypoint, FAST), quat, CLOSE)
        high = position[2] > self.release_height + REACHED
        if high and obj[2] > self.bin_top + REACHED:
            waypoint = np.array([goal[0], goal[1], self.release_height])
            return self.action(_toward(position, waypoint, FAST), quat, CLOSE)
        return self.action(position, quat, OPEN)

    def drop_point(self) -> np.ndarray:
        """Where the can is let go: the point of its quarter of the goal bin nearest the
        robot's base, :attr:`margin` inside the quarter's walls (the quarter's far corner is
        at the edge of the Panda's reach)."""
        env = self.env
        centre = env.target_position()
        assert centre is not None
        half = np.asarray(env.sim_env.bin_size[:2]) / 4
        base = np.asarray(env.sim_env.robots[0].base_pos[:2])
        low, high = centre[:2] - half + self.margin, centre[:2] + half - self.margin
        return np.concatenate([np.clip(base, low, high), centre[2:]])

    def _in_quarter(self, obj: np.ndarray) -> bool:
        """The can inside its quarter of the goal bin (robosuite's test, less the gripper's
        distance)."""
        return not self.env.sim_env.not_in_bin(obj, self.env.sim_env.object_id)

    def _clear(self, position: np.ndarray, obj: np.ndarray) -> np.ndarray:
        waypoint = np.array([position[0], position[1], self.clear_height])
        return _toward(position, waypoint, FAST)


EXPERTS = {"lift": LiftExpert, "can": CanExpert}


def make_expert(env: gym.Env) -> Any:
    """The scripted expert of ``env``'s task (``env`` as ``gym.make`` returns it): an object
    with ``reset()`` (after every ``env.reset``) and ``act()`` (the action for the current
    state), the protocol of ``drift_policy.dagger``'s loop."""
    base = env.unwrapped
    if not isinstance(base, RobosuiteEnv):
        raise TypeError(
            f"make_expert needs a robosuite_drift environment, got {type(base).__name__}"
        )
    return EXPERTS[base.task](env)
