"""Occluded pick and place: the cube starts behind a screen wall that hides it from the
camera's start position, so the camera must move before the gripper knows where to go."""

from __future__ import annotations

from typing import Any

from drift_envs.mvs_env import MVSEnv
from drift_envs.tasks.pick_place import PickPlaceTask

# The screen: a wall on the floor along world x, between the camera's start position (on its
# -y side) and the cube's start region (on its +y side). Half sizes and centre, m.
SCREEN_HALF = (0.20, 0.01, 0.12)
SCREEN_POS = (0.50, 0.0, 0.12)
# The cube's start region, behind the screen: its nearest start (y 0.11) leaves 0.045 m
# between the open fingers (turned up to 45 deg with the cube) and the wall's face, more than
# the IK's 0.03 m margin, so a top-down grasp fits.
OCCLUDED_CUBE_X = (0.35, 0.55)
OCCLUDED_CUBE_Y = (0.11, 0.19)
# The target, behind the screen too, at least 0.15 m from every cube start (rejection sampling).
OCCLUDED_TARGET_XY = (0.45, 0.33)
# The start pose: the TCP above the screen's middle, 0.09 m above its top; the camera where
# pick and place starts it, on the screen's near side and looking down at the TCP, so the
# screen stands between the camera and the cube (hidden on seeds 0-99: 0 of them show 20
# pixels of it at 96 x 96). See assets/xarm7_dual/README.md, "occluded.xml".
OCCLUDED_START_TCP = (0.45, 0.0, 0.33)
OCCLUDED_START_CAMERA = (0.75, -0.30, 0.50)


class OccludedTask(PickPlaceTask):
    """Pick and place behind a screen: the cube and the target lie behind the wall as the
    camera starts; sampling, success and reward as in :class:`PickPlaceTask`."""

    scene_xml = "occluded.xml"
    instruction = "find the green cube behind the wall and put it on the red target"
    target_xy = OCCLUDED_TARGET_XY
    cube_x = OCCLUDED_CUBE_X
    cube_y = OCCLUDED_CUBE_Y
    start_tcp = OCCLUDED_START_TCP
    start_camera = OCCLUDED_START_CAMERA


class OccludedEnv(MVSEnv):
    """``DriftMVS-Occluded-v0``: find a cube hidden behind a wall and put it on a target.

    The robot, the cube and the target of :class:`drift_envs.tasks.pick_place.PickPlaceEnv`,
    with a screen wall on the floor: 0.40 m long (x from 0.30 to 0.70), 0.02 m thick (at
    y = 0) and 0.24 m high. The camera starts on the wall's -y side; the cube and the target
    lie on its +y side, so the first image shows the wall, not the cube: the camera must
    move (over the wall or round its end) before the gripper can know where to go. Physics at
    1 kHz, 50 Hz control.

    ## Action space

    As in ``PickPlaceEnv``: ``action_space`` = ``"reduced_ee"`` (default, 10 numbers: TCP
    position, gripper roll, pitch and yaw relative to the top-down grasp, camera position,
    opening), ``"ee"`` (13) or ``"joint"`` (17), with the same bounds; absolute targets in
    [-1, 1], clipped; NaN, inf, a wrong shape or dtype raise ``ValueError``. The camera's
    orientation is not a ``reduced_ee`` action: it looks at the TCP (plus ``look_at_offset``);
    choosing where the camera stands (indices 6-8: x in [0.35, 1.1], y in [-0.6, 0.6], z in
    [0.15, 0.9] m) is what this task is about.

    ## Observation space

    As in ``PickPlaceEnv``: ``obs_type`` = ``"pixels_agent_pos"`` (default), ``"pixels"`` or
    ``"state"``; ``agent_pos`` (10) as there, and ``environment_state`` (16) with the same
    layout: cube position (3), cube quaternion (4), target position (3), cube minus TCP (3),
    target minus cube (3). A state-based policy is told where the cube is; a pixel-based one
    has to look.

    ## Rewards

    As in ``PickPlaceEnv``: ``"sparse"`` (default) 1.0 on success, else 0; ``"dense"``
    ``0.25 * (1 - tanh(10 |tcp - cube|)) + 0.5 * (1 - tanh(10 |cube - target|))``.

    ## Starting state

    Both arms start in one fixed pose: the TCP at (0.45, 0, 0.33) pointing down, 0.09 m above
    the middle of the wall's top, gripper open; the camera at (0.75, -0.30, 0.50) looking at
    the fingertips, on the wall's near side. The cube (0.05 m, 0.1 kg) rests on the floor
    behind the wall, its centre drawn uniformly from x in [0.35, 0.55], y in [0.11, 0.19]
    (rejection-sampled to lie at least 0.15 m from the target) and its yaw uniformly from
    [-pi/4, pi/4], all from ``self.np_random``. The target is fixed at (0.45, 0.33) on the
    floor (radius 0.02 m, no collision). The wall hides the cube: at 96 x 96 the first image
    shows none of it on seeds 0-99 (at least 20 pixels would count as in view). Seen from a
    camera on the wall's far side, for example above the cube's y at x 0.75, z 0.6, the cube
    and the target are in plain view.

    ## Episode end

    As in ``PickPlaceEnv``: terminated on success, the cube centre within 0.05 m of the
    target point (0.45, 0.33, 0.025); truncated after 500 steps by ``gym.make``'s
    ``TimeLimit``; a MuJoCo warning raises :class:`drift_envs.errors.SimulationUnstableError`.

    ## Information

    As in ``PickPlaceEnv``: ``is_success``; ``object_pixels`` and ``target_pixels``, the
    pixels of the ``viewpoint`` image showing the cube and the target (what the wall, the hand
    or an arm hides does not count), with pixel observations or ``visibility=True``.

    ## Arguments

    The keywords of ``PickPlaceEnv`` (``obs_type``, ``action_space``, ``width``, ``height``,
    ``render_mode``, ``render_width``, ``render_height``, ``render_quality``,
    ``reward_type``, ``ik_backend``, ``look_at_offset``, ``visibility``, ``camera``), with the same
    defaults and meanings.

    ## The wall and the IK

    The wall is a static world geom in geom group 2 (``drift_envs.scene.OBSTACLE_GROUP``): it
    stays in the IK's robot model, and both IK backends keep each arm (from link 4 out, the
    gripper and the camera included) 0.03 m clear of it, as they keep the arms apart. A
    target inside or behind the wall gives the closest pose that keeps the gap.

    ## Version History

    * v0: initial release (drift-mvs 0.4.0).
    """

    def __init__(self, **kwargs: Any):
        """Keywords as in ``PickPlaceEnv`` (see :class:`drift_envs.mvs_env.MVSEnv`)."""
        super().__init__(OccludedTask(), **self.check_keywords(kwargs))
