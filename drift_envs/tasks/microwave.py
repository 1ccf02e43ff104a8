"""Microwave: open a microwave oven's door on a kitchen counter by its handle."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from drift_envs.ik.targets import IKTargets
from drift_envs.mvs_env import MVSEnv
from drift_envs.rotations import GRIPPER_DOWN, from_relative_euler
from drift_envs.scene import TCP_SITE, RailPlacement
from drift_envs.tasks.base import Task

COUNTER_HEIGHT = 1.6  # m: the countertop, on which both rails stand
OVEN_XY = (0.45, 0.23)  # nominal centre of the oven's bottom face on the counter (m)
OVEN_SHIFT_X = (-0.03, 0.03)  # start range of the oven's offset from OVEN_XY (m)
OVEN_SHIFT_Y = (-0.04, 0.04)
DOOR_START = (0.0, 0.1)  # start range of the door's opening angle (rad)
SUCCESS_ANGLE = 0.5  # rad the door must be opened by
OVEN_TOP = 0.31  # m above the counter: the oven's outer height
# The start pose: the gripper in front of the oven, pointing at it (rolled a quarter turn from
# the top-down grasp, fingers closing vertically), open; the camera above, front right. The
# camera looks at the TCP, so the TCP's start decides what the first image shows: 0.2 m in
# front of the handle's nominal grasp point (0.505, -0.015, 1.755), 5 cm to its left and 4.5 cm
# above it, the handle is near the middle of the image for every oven shift and the hand is
# not between it and the camera. See assets/xarm7_dual/README.md, "Start pose and first image".
START_TCP = (0.45, -0.20, COUNTER_HEIGHT + 0.20)
START_EULER = (np.pi / 2, 0.0, 0.0)
START_CAMERA = (0.75, -0.35, COUNTER_HEIGHT + 0.50)


class MicrowaveTask(Task):
    """The oven, its door and handle, their sampling and the success test."""

    rails = RailPlacement(rail_height=COUNTER_HEIGHT)
    scene_xml = "microwave.xml"
    instruction = "open the microwave oven's door by its handle"
    ik_excluded_bodies = ("oven",)  # the oven and its door: the IK does not know them
    object_geoms = ("handle",)
    target_geoms = ("door_panel", "door_window")  # the door, which must open
    environment_state_size = 10

    def start_targets(self) -> IKTargets:
        return IKTargets(
            tcp_pos=np.array(START_TCP),
            tcp_rot=from_relative_euler(np.array(START_EULER), GRIPPER_DOWN),
            camera_pos=np.array(START_CAMERA),
            opening=0.085,
        )

    def bind(self, model: mujoco.MjModel) -> None:
        self.oven_body = model.body("oven").id
        self.door_body = model.body("door").id
        hinge = model.joint("door_hinge")
        self.door_qpos = int(hinge.qposadr[0])
        self.door_qvel = int(hinge.dofadr[0])
        self.handle_site = model.site("handle").id
        self.handle_geom = model.geom("handle").id
        self.tcp_site = model.site(TCP_SITE).id
        self.oven_nominal = np.array([*OVEN_XY, COUNTER_HEIGHT])

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        shift = np.array([rng.uniform(*OVEN_SHIFT_X), rng.uniform(*OVEN_SHIFT_Y), 0.0])
        # The oven is fixed to the world: moving it is a change of the model, made at reset.
        model.body_pos[self.oven_body] = self.oven_nominal + shift
        self.set_door(data, rng.uniform(*DOOR_START))

    def set_door(self, data: mujoco.MjData, opening: float) -> None:
        """Put the door at rest, opened by ``opening`` rad (0 closed)."""
        data.qpos[self.door_qpos] = -opening  # the hinge's range is [-2.094, 0]: negative opens
        data.qvel[self.door_qvel] = 0.0

    def door_opening(self, data: mujoco.MjData) -> float:
        """How far the door is open (rad, 0 closed, 2.094 at its stop)."""
        return float(-data.qpos[self.door_qpos])

    def oven_pos(self, data: mujoco.MjData) -> np.ndarray:
        return data.xpos[self.oven_body].copy()

    def handle_frame(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Grasp frame on the handle bar (position, rotation): z into the door, x vertical."""
        return (
            data.site_xpos[self.handle_site].copy(),
            data.site_xmat[self.handle_site].reshape(3, 3).copy(),
        )

    def hinge_point(self, data: mujoco.MjData) -> np.ndarray:
        """A point on the door's (vertical) hinge axis."""
        return data.xpos[self.door_body].copy()

    def environment_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        handle = self.handle_frame(data)[0]
        tcp = data.site_xpos[self.tcp_site]
        return np.concatenate(
            [[self.door_opening(data)], handle, self.oven_pos(data), handle - tcp]
        )

    def is_success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return self.door_opening(data) > SUCCESS_ANGLE

    def dense_reward(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        tcp = data.site_xpos[self.tcp_site]
        reach = 1.0 - np.tanh(10.0 * np.linalg.norm(tcp - self.handle_frame(data)[0]))
        opened = np.clip(self.door_opening(data) / SUCCESS_ANGLE, 0.0, 1.0)
        return float(0.25 * reach + 0.5 * opened)


class MicrowaveEnv(MVSEnv):
    """``DriftMVS-Microwave-v0``: open a microwave oven's door by its handle.

    The robot of :class:`drift_envs.tasks.pick_place.PickPlaceEnv` (two xArm7 arms on rails
    along world y, 0.9 m apart, a gripper arm and a camera arm whose camera IK keeps pointed
    at the fingertips) stands on a kitchen counter: the countertop and the rails' base are
    1.6 m above the floor. On the counter between the rails stands a microwave oven (0.50 m
    wide, 0.38 m deep, 0.31 m high) with its front towards -y; its door (0.36 m wide) turns on
    a vertical hinge at the front-left edge and has a horizontal bar handle near its free edge.
    Physics at 1 kHz, 50 Hz control.

    ## Action space

    As in ``PickPlaceEnv`` (``action_space`` = ``"reduced_ee"`` (default, 10 numbers),
    ``"ee"`` (13) or ``"joint"`` (17); absolute targets in [-1, 1], clipped; NaN, inf, a wrong
    shape or dtype raise ``ValueError``), except that every height bound is raised by the
    counter's 1.6 m, so that the bounds are the same *relative to the rails*:

    | Index | Action (``reduced_ee``)                  | Min    | Max   | Unit |
    |-------|------------------------------------------|--------|-------|------|
    | 0     | gripper TCP x                            | 0.1    | 0.8   | m    |
    | 1     | gripper TCP y                            | -0.5   | 0.5   | m    |
    | 2     | gripper TCP z                            | 1.6    | 2.2   | m    |
    | 3-5   | gripper roll, pitch, yaw (relative to the top-down grasp) | -pi | pi | rad |
    | 6     | camera x                                 | 0.35   | 1.1   | m    |
    | 7     | camera y                                 | -0.6   | 0.6   | m    |
    | 8     | camera z                                 | 1.75   | 2.5   | m    |
    | 9     | gripper opening (distance between pads)  | 0.0    | 0.085 | m    |

    Pointing the gripper at the oven's front (TCP z axis along world +y, fingers closing
    vertically) is roll = pi/2, pitch = 0; turning it with the door adds to the yaw.

    ## Observation space

    As in ``PickPlaceEnv`` (``obs_type`` = ``"pixels_agent_pos"``, ``"pixels"`` or
    ``"state"``; ``agent_pos`` normalised with the bounds above). ``environment_state``:

    | Index | Observation                                                  | Unit |
    |-------|--------------------------------------------------------------|------|
    | 0     | door opening angle (0 closed, 2.094 at its stop)             | rad  |
    | 1-3   | handle grasp point (middle of the bar), world frame          | m    |
    | 4-6   | oven position (centre of its bottom face), world frame       | m    |
    | 7-9   | handle grasp point minus the TCP                             | m    |

    ## Rewards

    ``reward_type="sparse"`` (default): 1.0 on success, else 0. ``"dense"``: 1.0 on success,
    else ``0.25 * (1 - tanh(10 |tcp - handle|)) + 0.5 * min(opening / 0.5, 1)``.

    ## Starting state

    Both arms start in one fixed pose: the TCP at (0.45, -0.20, 1.80) pointing at the oven
    (roll pi/2), 0.2 m in front of the handle, gripper open; the camera at (0.75, -0.35, 2.10)
    looking at the fingertips and past them at the handle (in view at reset on all of seeds
    0-99: at least 20 handle pixels in the 96 x 96 image, median 81, fewest 68).
    The oven stands at (0.45, 0.23) on the counter shifted by x in [-0.03, 0.03] and y in
    [-0.04, 0.04] m, and the door starts at rest opened by an angle in [0, 0.1] rad, all
    uniform from ``self.np_random``.

    ## Episode end

    Terminated on success: the door opened by more than 0.5 rad. Truncated after 500 steps
    (10 s) by the ``TimeLimit`` that ``gym.make`` adds. ``info["is_success"]`` at every step.
    A MuJoCo warning raises :class:`drift_envs.errors.SimulationUnstableError` (never a silent
    reset).

    ## Information

    As ``PickPlaceEnv``'s: ``is_success`` (the door open by 0.5 rad), and with pixel
    observations (or ``visibility=True``) ``object_pixels``, the pixels of the ``viewpoint``
    image that show the handle, and ``target_pixels``, those that show the door (its panel
    and window: the part that must move).

    ## Arguments

    The keywords of ``PickPlaceEnv``: ``obs_type``, ``action_space``, ``width``, ``height``,
    ``render_mode``, ``render_width``, ``render_height``, ``render_quality``, ``reward_type``,
    ``ik_backend``, ``look_at_offset``, ``visibility``, ``camera``.

    ## Version History

    * v0: initial release (drift-mvs 0.1.0).
    * v0 in drift-mvs 0.2.0 (the id was kept): the TCP starts at (0.45, -0.20, 1.80), was
      (0.35, -0.25, 1.82), so that the handle is in the first image; the expert's episodes are
      shorter (98 steps on average, were 117), so demonstrations collected with 0.1.0 differ
      from new ones. The ``overview`` camera moved with pick and place's (raised by the
      counter's 1.6 m). Unknown keywords raise :class:`drift_envs.errors.UnknownKeywordError`
      (a ``TypeError``, as before).
    * v0 in drift-mvs 0.4.0: ``info`` carries ``object_pixels`` and ``target_pixels`` (keyword
      ``visibility``); keyword ``camera`` (``"fixed"``: a fixed-camera control); with the
      defaults, observations, rewards and dynamics are unchanged.
    """

    def __init__(self, **kwargs: Any):
        """Keywords as in the table above (see :class:`drift_envs.mvs_env.MVSEnv`)."""
        super().__init__(MicrowaveTask(), **self.check_keywords(kwargs))
