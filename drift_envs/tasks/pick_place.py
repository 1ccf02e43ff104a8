"""Pick and place: carry a green cube onto a red target on the floor."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from drift_envs.ik.targets import IKTargets
from drift_envs.mvs_env import MVSEnv
from drift_envs.rotations import GRIPPER_DOWN
from drift_envs.scene import TCP_SITE
from drift_envs.tasks.base import Task

CUBE_HALF = 0.025
TARGET_XY = (0.45, 0.10)
SUCCESS_RADIUS = 0.05
MIN_START_DISTANCE = 0.15
# Start region of the cube centre (rejection-sampled to keep MIN_START_DISTANCE from the target).
CUBE_X = (0.35, 0.55)
CUBE_Y = (-0.10, 0.05)
CUBE_YAW = (-np.pi / 4, np.pi / 4)  # a cube repeats every quarter turn
# The start pose. The camera looks at the TCP, so the TCP's start decides what the first image
# shows: over the middle of the cube's start region (x 0.45, y -0.025), 0.25 m up (0.2 m above
# the cube's top), the whole start region is in the image (a cube anywhere on a 5 x 4 grid
# over it, turned 0 or 45 deg, shows at least 77 pixels at 96 x 96) and the hand is above the
# cube, not between it and the camera. See assets/xarm7_dual/README.md, "Start pose and
# first image".
START_TCP = (0.45, -0.025, 0.25)
START_CAMERA = (0.75, -0.30, 0.50)


class PickPlaceTask(Task):
    """The cube, the target, their sampling and the success test."""

    scene_xml = "pick_place.xml"
    instruction = "pick up the green cube and put it on the red target"
    ik_excluded_bodies = ("cube", "target")
    object_geoms = ("cube",)
    target_geoms = ("target",)
    environment_state_size = 16
    #: Where the target lies on the floor (x, y), m.
    target_xy: tuple[float, float] = TARGET_XY
    #: The cube centre's start region (x range, y range), m.
    cube_x: tuple[float, float] = CUBE_X
    cube_y: tuple[float, float] = CUBE_Y
    #: The start pose: TCP (pointing down) and camera positions, m.
    start_tcp: tuple[float, float, float] = START_TCP
    start_camera: tuple[float, float, float] = START_CAMERA

    def start_targets(self) -> IKTargets:
        return IKTargets(
            tcp_pos=np.array(self.start_tcp),
            tcp_rot=GRIPPER_DOWN,
            camera_pos=np.array(self.start_camera),
            opening=0.085,
        )

    def bind(self, model: mujoco.MjModel) -> None:
        joint = model.joint("cube")
        self.cube_qpos = int(joint.qposadr[0])
        self.cube_qvel = int(joint.dofadr[0])
        self.cube_body = model.body("cube").id
        self.cube_geom = model.geom("cube").id
        self.tcp_site = model.site(TCP_SITE).id
        self.target_pos = np.array([*self.target_xy, CUBE_HALF])
        model.body("target").pos[:2] = self.target_xy

    def sample_cube_xy(self, rng: np.random.Generator) -> np.ndarray:
        """Uniform over the start region, at least MIN_START_DISTANCE from the target."""
        while True:
            xy = np.array([rng.uniform(*self.cube_x), rng.uniform(*self.cube_y)])
            if np.linalg.norm(xy - self.target_pos[:2]) >= MIN_START_DISTANCE:
                return xy

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        xy = self.sample_cube_xy(rng)
        yaw = rng.uniform(*CUBE_YAW)
        self.place_cube(data, np.array([*xy, CUBE_HALF]), yaw)

    def place_cube(self, data: mujoco.MjData, pos: np.ndarray, yaw: float = 0.0) -> None:
        """Put the cube at ``pos`` turned by ``yaw`` about the vertical, at rest."""
        q = self.cube_qpos
        data.qpos[q : q + 3] = pos
        data.qpos[q + 3 : q + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        data.qvel[self.cube_qvel : self.cube_qvel + 6] = 0.0

    def cube_pos(self, data: mujoco.MjData) -> np.ndarray:
        return data.qpos[self.cube_qpos : self.cube_qpos + 3].copy()

    def cube_quat(self, data: mujoco.MjData) -> np.ndarray:
        return data.qpos[self.cube_qpos + 3 : self.cube_qpos + 7].copy()

    def environment_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        cube = self.cube_pos(data)
        tcp = data.site_xpos[self.tcp_site]
        return np.concatenate(
            [cube, self.cube_quat(data), self.target_pos, cube - tcp, self.target_pos - cube]
        )

    def is_success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return bool(np.linalg.norm(self.cube_pos(data) - self.target_pos) < SUCCESS_RADIUS)

    def dense_reward(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        tcp = data.site_xpos[self.tcp_site]
        cube = self.cube_pos(data)
        reach = 1.0 - np.tanh(10.0 * np.linalg.norm(tcp - cube))
        place = 1.0 - np.tanh(10.0 * np.linalg.norm(cube - self.target_pos))
        return float(0.25 * reach + 0.5 * place)


class PickPlaceEnv(MVSEnv):
    """``DriftMVS-PickPlace-v0``: pick up a green cube and put it on a red target.

    Two UFactory xArm7 arms stand on linear rails along world y, 0.9 m apart: the *gripper
    arm* (rail at x = 0, parallel-jaw gripper) and the *camera arm* (rail at x = 0.9, a
    D435-like camera named ``viewpoint`` on its flange). The agent moves the gripper and the
    camera's position; inverse kinematics (mink) drives both rails and all fourteen joints,
    points the camera's optical axis at the gripper's fingertips and keeps the image level.
    Physics runs at 1 kHz with 20 substeps per action (50 Hz control).

    ## Action space

    ``action_space="reduced_ee"`` (default): ``Box(-1, 1, (10,), float32)``, absolute targets
    mapped linearly from [-1, 1] to the physical bounds below (world frame). Finite values
    outside [-1, 1] are clipped to it; NaN, inf, a wrong shape or a non-numeric dtype raise
    ``ValueError`` (:class:`drift_envs.errors.InvalidActionError`).

    | Index | Action                                   | Min    | Max   | Unit |
    |-------|------------------------------------------|--------|-------|------|
    | 0     | gripper TCP x                            | 0.1    | 0.8   | m    |
    | 1     | gripper TCP y                            | -0.5   | 0.5   | m    |
    | 2     | gripper TCP z                            | 0.0    | 0.6   | m    |
    | 3     | gripper roll (about world x)             | -pi    | pi    | rad  |
    | 4     | gripper pitch (about world y)            | -pi    | pi    | rad  |
    | 5     | gripper yaw (about world z)              | -pi    | pi    | rad  |
    | 6     | camera x                                 | 0.35   | 1.1   | m    |
    | 7     | camera y                                 | -0.6   | 0.6   | m    |
    | 8     | camera z                                 | 0.15   | 0.9   | m    |
    | 9     | gripper opening (distance between pads)  | 0.0    | 0.085 | m    |

    The gripper angles are extrinsic x-y-z Euler angles *relative to the top-down grasp*
    (TCP z axis down, fingers opening along world y), so a top-down grasp reads (0, 0, 0) and
    the singularity (pitch = +-pi/2) is a horizontal gripper. The camera's orientation is not
    an action: it looks at the look-at point (keyword ``look_at_offset``, in the TCP frame;
    default the TCP, midway between the finger pads) with a level image. The rails are not
    actions either: the IK uses them. Targets out of reach give the closest reachable pose.

    ``action_space="ee"``: ``Box(-1, 1, (13,))``: indices 0-8 as above, 9-11 the camera's
    roll, pitch, yaw (bounds +-pi) relative to a level camera looking along world -x, 12 the
    opening. ``action_space="joint"``: ``Box(-1, 1, (17,))``: gripper rail and camera rail
    (+-0.37 m), the gripper arm's joints 1-7 then the camera arm's joints 1-7 (the xArm7
    ranges, joints 1, 3, 5, 7 narrowed to +-pi, read from the model), the opening; sent to
    the servos directly. ``env.actions`` is the space's object
    (:mod:`drift_envs.action_spaces`): its layout (``env.actions.layout``, also
    ``env.action_layout``) and its maps from actions to servo targets and from expert
    commands to actions.

    ## Observation space

    A ``Dict``; keyword ``obs_type``:

    - ``"pixels_agent_pos"`` (default): ``{"pixels": {"viewpoint": uint8 (height, width, 3)},
      "agent_pos": float32 (10,)}``;
    - ``"pixels"``: ``{"pixels": {"viewpoint": ...}}``;
    - ``"state"``: ``{"agent_pos": float32 (10,), "environment_state": float32 (16,)}``.

    ``agent_pos`` is the *measured* pose in the reduced action's layout, normalised with the
    same bounds (so it lies in [-1, 1] while the robot is inside them):

    | Index | Observation                         | Normalised from |
    |-------|-------------------------------------|-----------------|
    | 0-2   | gripper TCP position                | action 0-2      |
    | 3-5   | gripper Euler angles (as above)     | action 3-5      |
    | 6-8   | camera optical-centre position      | action 6-8      |
    | 9     | opening between the finger pads     | action 9        |

    ``environment_state`` (not normalised, world frame):

    | Index | Observation                                   | Unit |
    |-------|-----------------------------------------------|------|
    | 0-2   | cube centre position                          | m    |
    | 3-6   | cube orientation quaternion (w, x, y, z)      |      |
    | 7-9   | target position (at cube-centre height)       | m    |
    | 10-12 | cube centre minus the TCP                     | m    |
    | 13-15 | target minus the cube centre                  | m    |

    The two differences are redundant with the rest (``agent_pos`` holds the TCP) but spare a
    state-based policy from learning to subtract two differently normalised inputs (robomimic's
    object observations carry the same kind of gripper-to-object vector). Measured with the
    reference diffusion policy (60 demonstrations, batches of 64, a (32, 64, 128) U-Net), the
    success rate after 4000 and 6000 batches was 0.8 and 1.0 (20 seeds) with them, 0.5 and
    0.7 (10 seeds) without.

    ## Rewards

    ``reward_type="sparse"`` (default): 1.0 on success, else 0. ``"dense"``: 1.0 on success,
    else ``0.25 * (1 - tanh(10 |tcp - cube|)) + 0.5 * (1 - tanh(10 |cube - target|))``.

    ## Starting state

    Both arms start in one fixed pose: the TCP at (0.45, -0.025, 0.25) pointing down, over the
    middle of the cube's start region, gripper open; the camera at (0.75, -0.30, 0.50) looking
    at the fingertips. The camera follows the TCP, so this start is what makes the first image
    show the work: the cube is in view at reset wherever it starts (at least 20 of its pixels
    in the 96 x 96 image on all of seeds 0-99, median 102, fewest 71) and the hand is above
    it, not in front of it. The cube (0.05 m, 0.1 kg) rests on the floor with its centre drawn
    uniformly from x in [0.35, 0.55], y in [-0.10, 0.05] (rejection-sampled to lie at least
    0.15 m from the target) and a yaw uniform in [-pi/4, pi/4], all from ``self.np_random``.
    The target is fixed at (0.45, 0.10) on the floor (radius 0.02 m, no collision).

    ## Episode end

    Terminated on success: the cube centre within 0.05 m of the target point (0.45, 0.10,
    0.025). Truncated after 500 steps (10 s) by the ``TimeLimit`` that ``gym.make`` adds.
    ``info["is_success"]`` reports success at every step (see "Information"). A MuJoCo
    warning (diverging simulation, full contact buffer, ...) raises
    :class:`drift_envs.errors.SimulationUnstableError`; the env then refuses to step until
    ``reset`` and never resets on its own.

    ## Information

    ``info`` on reset and on every step:

    | Key           | Meaning                                                            |
    |---------------|--------------------------------------------------------------------|
    | is_success    | the cube is on the target (the episode-end test)                    |
    | object_pixels | pixels of the ``viewpoint`` image that show the cube               |
    | target_pixels | pixels of the ``viewpoint`` image that show the target             |

    The pixel counts come from a segmentation pass of the arm camera at the observation's
    image size (``width`` x ``height``): what the hand or an arm hides does not count. They
    are there with pixel observations, and with ``obs_type="state"`` when the env is made
    with ``visibility=True`` (a state env renders nothing unless asked, and needs no OpenGL);
    ``visibility=False`` leaves them out. The pass costs about as much as the colour image
    (``benchmarks/env_speed.py``).

    ## Fixed camera

    ``camera="fixed"`` holds the camera at its start position whatever the action asks: in
    ``reduced_ee`` the camera's position targets are replaced by the start position and the
    IK still turns it to look at the look-at point (so the TCP stays in the image); in ``ee``
    the commanded orientation is replaced by that same look-at orientation; in ``joint`` the
    camera rail and the camera arm's joints stay at their start values. The action space is
    unchanged, so any learner runs as it is: the control that measures what moving the camera
    is worth. The scripted experts read the simulator, not the image, and succeed either way.

    ## Arguments

    | Keyword          | Default              | Meaning                                         |
    |------------------|----------------------|-------------------------------------------------|
    | obs_type         | "pixels_agent_pos"   | "pixels_agent_pos", "pixels" or "state"         |
    | action_space     | "reduced_ee"         | "reduced_ee", "ee" or "joint"                   |
    | width, height    | 96, 96               | size of the ``viewpoint`` image                 |
    | render_mode      | None                 | "rgb_array": ``render()`` returns the overview  |
    | render_width, render_height | 640, 480 | size of ``render()`` frames                |
    | render_quality   | "fast"               | "pretty" adds shadows and 4x multisampling      |
    | reward_type      | "sparse"             | "sparse" or "dense"                             |
    | ik_backend       | "mink"               | "mink" or "placo" (needs the extra ``placo``)   |
    | look_at_offset   | (0, 0, 0)            | look-at point in the TCP frame (m)              |
    | visibility       | None                 | pixel counts in info (None: with pixel obs)     |
    | camera           | "active"             | "fixed": the camera stays where it starts       |

    ## Version History

    * v0: initial release (drift-mvs 0.1.0).
    * v0 in drift-mvs 0.2.0 (the id was kept): the TCP starts at (0.45, -0.025, 0.25), was
      (0.30, 0, 0.30), so that the cube is in the first image; the expert's episodes are
      shorter (126 steps on average, were 143), so demonstrations collected with 0.1.0 differ
      from new ones. The ``overview`` camera is closer (at (0.40, -1.05, 0.95), fovy 45; was
      (0.45, -1.35, 1.0), fovy 50). Unknown keywords raise
      :class:`drift_envs.errors.UnknownKeywordError` (a ``TypeError``, as before).
    * v0 in drift-mvs 0.4.0: ``info`` carries ``object_pixels`` and ``target_pixels`` (keyword
      ``visibility``); keyword ``camera`` (``"fixed"``: a fixed-camera control); with the
      defaults, observations, rewards and dynamics are unchanged.
    """

    def __init__(self, **kwargs: Any):
        """Keywords as in the table above (see :class:`drift_envs.mvs_env.MVSEnv`)."""
        super().__init__(PickPlaceTask(), **self.check_keywords(kwargs))
