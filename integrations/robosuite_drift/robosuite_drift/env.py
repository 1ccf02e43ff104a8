"""robosuite's Lift and Can (``PickPlaceCan``) as Gymnasium environments for the DRIFT-DAgger
loop: a Panda arm under robosuite's operational-space pose controller (OSC_POSE), driven by
absolute end-effector targets with a quaternion for the orientation.

**Actions** (8 numbers, a Box in physical units): the target position of the gripper's grip
site in the world frame (metres, 3), its target orientation as a quaternion (x, y, z, w; any
non-zero length, normalised here; a zero quaternion keeps the current orientation), and the
gripper command (-1 open, +1 closed). The target is absolute; each step the wrapper hands the
controller the motion toward it, at most :data:`MAX_STEP_M` (5 cm) and :data:`MAX_TURN_RAD`
(0.5 rad) per 50 ms step (robosuite's own OSC_POSE limits, direction kept), so a far target
is approached over several steps and a learner cannot command a jump. Positions outside the
workspace box (:data:`WORKSPACE_LOW`, :data:`WORKSPACE_HIGH`) are clipped to it.

**Observations** (``obs_type="state"``, the paper's state: proprioception and the object's
state): ``agent_pos`` (8 numbers, laid out as the action) holds the grip site's position, its
orientation (x, y, z, w) and the fingers' opening in metres; ``environment_state`` (10) the
object's position, its orientation (x, y, z, w, ``w >= 0``) and the grip site's position minus
the object's: the three parts of the ``object`` observation that robomimic's Lift data holds
(Can uses the same three, in the same layout). ``obs_type="pixels_agent_pos"``: the
``agentview`` camera's image (``pixels/agentview``, ``height`` x ``width``, 84 x 84 by default)
and ``agent_pos``, rendered by MuJoCo (EGL on a headless machine) without shadows and
reflections unless ``render_quality="pretty"``. Quaternions are put on one side
(:mod:`robosuite_drift.rotations`), so equal orientations read as equal numbers.

**Episodes** end (``terminated``) when robosuite's own ``_check_success`` holds, which is also
``info["is_success"]``; the step cap (500 by default, ``max_episode_steps``) truncates.
robosuite's randomness (the object's placement, the arm's start noise) draws from one
generator, which :meth:`RobosuiteEnv.reset` reseeds from the env's ``np_random``: the same
``reset(seed=s)`` gives the same episode, in any env. The model is built once, with a fixed
seed, so what robosuite draws when it builds it is the same in every env and episode: Lift's
cube has one size (robosuite draws its half-sides in [2.0, 2.2] cm; a hard reset, which this
wrapper does not do, would draw it anew).
"""

from __future__ import annotations

import logging
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from robosuite_drift import rotations

#: The robosuite environment class of each task.
TASK_CLASSES = {"lift": "Lift", "can": "PickPlaceCan"}
OBS_TYPES = ("state", "pixels_agent_pos")
#: As drift_envs' render_quality: "fast" renders without shadows, reflections and
#: multisampling (a quarter of the cost on a CPU's software renderer: 14 against 56 ms for an
#: 84 x 84 agentview frame); "pretty" as robosuite renders.
QUALITIES = ("fast", "pretty")
CAMERA = "agentview"
CONTROL_FREQ = 20  # Hz: robosuite's default and robomimic's data
#: The seed robosuite builds its model with (the episodes' randomness follows reset's seed).
MODEL_SEED = 0

#: Per step, the furthest the controller's goal moves toward the target (robosuite's OSC_POSE
#: output limits; a larger motion is scaled down, its direction kept).
MAX_STEP_M = 0.05
MAX_TURN_RAD = 0.5

#: The box the position targets are clipped to (world frame, metres): the tables of both tasks
#: and the air above them.
WORKSPACE_LOW = np.array([-0.35, -0.55, 0.78])
WORKSPACE_HIGH = np.array([0.45, 0.6, 1.3])

#: Bounds of every position the observations hold (the room around the robot, metres) and of
#: the fingers' opening.
ROOM_LOW = np.array([-2.0, -2.0, 0.0])
ROOM_HIGH = np.array([2.0, 2.0, 3.0])
MAX_OPENING = 0.1

AGENT_POS_LABELS = ("x", "y", "z", "qx", "qy", "qz", "qw", "opening")
ACTION_LABELS = ("x", "y", "z", "qx", "qy", "qz", "qw", "gripper")
ENVIRONMENT_STATE_DIM = 10
#: The index of the gripper in the action and of the fingers' opening in ``agent_pos``.
GRIPPER = 7

# Messages robosuite logs when it is imported, about parts this wrapper does not use (its extra
# robot models, a whole-body IK for humanoids, a file of private settings): not shown.
_IMPORT_NOISE = ("robosuite_models", "mink-based whole-body IK", "private macro file",
                 "It is recommended to use a private macro file", "setup_macros.py")  # fmt: skip


class _DropImportNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not any(text in record.getMessage() for text in _IMPORT_NOISE)


def import_robosuite() -> Any:
    """``robosuite``, imported without its notices about unused parts, its logger at WARNING
    (it announces every controller file it loads at INFO)."""
    logger = logging.getLogger("robosuite_logs")
    if not any(isinstance(f, _DropImportNoise) for f in logger.filters):
        logger.addFilter(_DropImportNoise())
    try:
        import robosuite
    except ImportError as error:
        raise ImportError(
            "robosuite_drift needs robosuite 1.5 and MuJoCo 3.3 (make venv-robosuite builds "
            f"that environment, .venv-robosuite): {error}"
        ) from error
    logger.setLevel(logging.WARNING)
    return robosuite


def _controller_config(robosuite: Any) -> dict[str, Any]:
    """The Panda's default composite controller (OSC_POSE for the arm, GRIP for the gripper)
    with its input in the world frame: the wrapper computes motions in world coordinates."""
    config = robosuite.load_composite_controller_config(robot="Panda")
    arm = config["body_parts"]["right"]
    if arm["type"] != "OSC_POSE":
        raise RuntimeError(f"robosuite's Panda arm controller is {arm['type']}, not OSC_POSE")
    arm["input_ref_frame"] = "world"
    return config


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def _check_size(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


class RobosuiteEnv(gym.Env):
    """One robosuite task (``"lift"`` or ``"can"``) behind the Gymnasium API; see the module
    docstring for its spaces. ``render()`` (``render_mode="rgb_array"``) films
    ``render_camera`` at ``render_width`` x ``render_height``; ``render_quality`` applies to
    every image, the observations' too."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FREQ}

    def __init__(
        self,
        task: str,
        *,
        obs_type: str = "state",
        width: int = 84,
        height: int = 84,
        render_mode: str | None = None,
        render_width: int = 256,
        render_height: int = 256,
        render_camera: str = "frontview",
        render_quality: str = "fast",
    ) -> None:
        self.task = _check_choice("task", task, tuple(TASK_CLASSES))
        self.obs_type = _check_choice("obs_type", obs_type, OBS_TYPES)
        self.width, self.height = _check_size("width", width), _check_size("height", height)
        self.render_width = _check_size("render_width", render_width)
        self.render_height = _check_size("render_height", render_height)
        if render_mode is not None:
            _check_choice("render_mode", render_mode, tuple(self.metadata["render_modes"]))
        self.render_mode = render_mode
        self.render_camera = render_camera
        self.render_quality = _check_choice("render_quality", render_quality, QUALITIES)
        robosuite = import_robosuite()
        self.sim_env = robosuite.make(
            TASK_CLASSES[task],
            robots="Panda",
            controller_configs=_controller_config(robosuite),
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=False,  # the object's state is read from the simulator here
            reward_shaping=False,
            control_freq=CONTROL_FREQ,
            horizon=10**9,  # the episode's end is the TimeLimit's
            ignore_done=True,
            # One model for every episode (a hard reset rebuilds it: 0.2 s a reset), drawn
            # with a fixed seed: what robosuite randomises when it builds the model (Lift's
            # cube size) is the same in every env.
            hard_reset=False,
            seed=MODEL_SEED,
        )
        cameras = [self._model.camera(i).name for i in range(self._model.ncam)]
        for name, camera in (("render_camera", render_camera), ("camera", CAMERA)):
            _check_choice(name, camera, tuple(cameras))
        robot = self.sim_env.robots[0]
        self._site = robot.eef_site_id["right"]
        self._fingers = list(robot._ref_gripper_joint_pos_indexes["right"])
        self._gripper = robot.gripper["right"]
        self.object = self.sim_env.cube if task == "lift" else self._can()
        self._object_body = self._model.body(self.object.root_body).id
        self._renderers: dict[tuple[int, int], Any] = {}
        if self.render_quality == "fast":
            self._model.vis.quality.offsamples = 0
        self.action_space = spaces.Box(
            np.concatenate([WORKSPACE_LOW, -np.ones(5)]).astype(np.float32),
            np.concatenate([WORKSPACE_HIGH, np.ones(5)]).astype(np.float32),
            dtype=np.float32,
        )
        self.observation_space = self._make_observation_space()

    # -- the simulator --------------------------------------------------------------------

    @property
    def _model(self) -> Any:
        return self.sim_env.sim.model._model

    @property
    def _data(self) -> Any:
        return self.sim_env.sim.data._data

    def _can(self) -> Any:
        (can,) = [o for o in self.sim_env.objects if o.name == "Can"]
        return can

    def eef_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The grip site's position and rotation matrix (world frame): what the controller
        moves."""
        data = self._data
        return data.site_xpos[self._site].copy(), data.site_xmat[self._site].reshape(3, 3).copy()

    def eef_quat(self) -> np.ndarray:
        """The grip site's orientation (x, y, z, w), on the side of the gripper pointing down."""
        return rotations.same_side(
            rotations.matrix_to_quat(self.eef_pose()[1]), rotations.GRIPPER_DOWN
        )

    def opening(self) -> float:
        """The distance between the two fingers' joints (metres; about 0.08 open, 0 closed)."""
        q = self._data.qpos[self._fingers]
        return float(q[0] - q[1])

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The object's position (world frame) and orientation (x, y, z, w, ``w >= 0``)."""
        data = self._data
        quat = rotations.from_wxyz(data.xquat[self._object_body])
        return data.xpos[self._object_body].copy(), rotations.scalar_positive(quat)

    def is_grasping(self) -> bool:
        """Both finger pads touch the object (robosuite's own grasp test)."""
        return bool(self.sim_env._check_grasp(gripper=self._gripper, object_geoms=self.object))

    def is_success(self) -> bool:
        """robosuite's ``_check_success``: the cube lifted 4 cm above the table (Lift); the
        can inside its bin's quarter with the gripper away from it (Can)."""
        return bool(self.sim_env._check_success())

    def table_height(self) -> float:
        """The height of the surface the object starts on."""
        if self.task == "lift":
            return float(self.sim_env.model.mujoco_arena.table_offset[2])
        return float(self.sim_env.bin1_pos[2])

    def target_position(self) -> np.ndarray | None:
        """Can: the centre of the can's quarter of the goal bin (floor height); Lift: None."""
        if self.task != "can":
            return None
        return np.asarray(self.sim_env.target_bin_placements[self.sim_env.object_id], float)

    # -- the Gymnasium API ----------------------------------------------------------------

    def _make_observation_space(self) -> spaces.Dict:
        unit = np.ones(4)
        agent_pos = spaces.Box(
            np.concatenate([ROOM_LOW, -unit, [0.0]]).astype(np.float32),
            np.concatenate([ROOM_HIGH, unit, [MAX_OPENING]]).astype(np.float32),
            dtype=np.float32,
        )
        if self.obs_type == "state":
            span = ROOM_HIGH - ROOM_LOW
            state = spaces.Box(
                np.concatenate([ROOM_LOW, -unit, -span]).astype(np.float32),
                np.concatenate([ROOM_HIGH, unit, span]).astype(np.float32),
                dtype=np.float32,
            )
            return spaces.Dict({"agent_pos": agent_pos, "environment_state": state})
        image = spaces.Box(0, 255, (self.height, self.width, 3), np.uint8)
        return spaces.Dict({"agent_pos": agent_pos, "pixels": spaces.Dict({CAMERA: image})})

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        # robosuite's placement samplers and the robot's start noise hold this one generator:
        # reseeded in place, they all follow the env's np_random.
        draw = int(self.np_random.integers(2**63))
        self.sim_env.rng.bit_generator.state = np.random.PCG64(draw).state
        self.sim_env.reset()
        return self._observation(), {"is_success": self.is_success()}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict]:
        target = self._check_action(action)
        position, matrix = self.eef_pose()
        motion = _limited(target[:3] - position, MAX_STEP_M)
        norm = float(np.linalg.norm(target[3:7]))
        turn = np.zeros(3)
        if norm > 1e-6:
            turn = _limited(rotations.rotation_to(target[3:7] / norm, matrix), MAX_TURN_RAD)
        command = np.concatenate([motion / MAX_STEP_M, turn / MAX_TURN_RAD, target[7:]])
        _, reward, _, _ = self.sim_env.step(command)
        success = self.is_success()
        return self._observation(), float(reward), success, False, {"is_success": success}

    def render(self) -> np.ndarray | None:
        """``render_camera`` at ``render_width`` x ``render_height`` (uint8, H x W x 3)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return self.render_camera_image(self.render_camera, self.render_width, self.render_height)

    def render_camera_image(self, camera: str, width: int, height: int) -> np.ndarray:
        """Any camera of the scene at any size (uint8, height x width x 3); one MuJoCo
        renderer per size, made on first use."""
        import mujoco

        renderer = self._renderers.get((width, height))
        if renderer is None:
            renderer = mujoco.Renderer(self._model, height=height, width=width)
            self._renderers[width, height] = renderer
        renderer.update_scene(self._data, camera=camera)
        if self.render_quality == "fast":
            flags = renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return renderer.render().copy()

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        self.sim_env.close()

    # -- inside ---------------------------------------------------------------------------

    def agent_pos(self) -> np.ndarray:
        position, _ = self.eef_pose()
        return np.concatenate([position, self.eef_quat(), [self.opening()]]).astype(np.float32)

    def environment_state(self) -> np.ndarray:
        position, quat = self.object_pose()
        eef, _ = self.eef_pose()
        return np.concatenate([position, quat, eef - position]).astype(np.float32)

    def _observation(self) -> dict[str, Any]:
        if self.obs_type == "state":
            return {"agent_pos": self.agent_pos(), "environment_state": self.environment_state()}
        image = self.render_camera_image(CAMERA, self.width, self.height)
        return {"agent_pos": self.agent_pos(), "pixels": {CAMERA: image}}

    def _check_action(self, action: Any) -> np.ndarray:
        """The action as float64, its position clipped to the workspace; malformed or
        non-finite actions are refused with a ValueError."""
        arr = np.asarray(action, dtype=np.float64)
        if arr.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {arr.shape}")
        if not np.isfinite(arr).all():
            bad = [f"{ACTION_LABELS[i]}={arr[i]}" for i in np.flatnonzero(~np.isfinite(arr))]
            raise ValueError(f"action has non-finite entries: {', '.join(bad)}")
        return np.clip(arr, self.action_space.low, self.action_space.high)


def _limited(vector: np.ndarray, largest: float) -> np.ndarray:
    """``vector`` scaled down, direction kept, so that no component exceeds ``largest``."""
    peak = float(np.max(np.abs(vector)))
    return vector * (largest / peak) if peak > largest else vector
