"""The task-agnostic MVS environment: two xArm7 arms on rails, a gripper and a camera.

A :class:`drift_envs.tasks.base.Task` supplies the scene content, reset sampling, success and
``environment_state``; an :class:`drift_envs.action_spaces.ActionSpace` turns actions into
servo targets; this class owns the simulation, the IK, the observation space, rendering and
error handling. The task environments (for example
:class:`drift_envs.tasks.pick_place.PickPlaceEnv`) document the spaces in Gymnasium's table
style.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from drift_envs import scene
from drift_envs.action_spaces import ACTION_SPACES, ActionSpace, make_action_space
from drift_envs.arguments import check_choice, check_keywords, check_positive_int
from drift_envs.errors import InvalidActionError, InvalidArgumentError, SimulationUnstableError
from drift_envs.ik import IK_BACKENDS, make_ik_backend
from drift_envs.rendering import (
    QUALITIES,
    CameraView,
    ensure_offscreen_size,
    prepare_model_for_rendering,
)
from drift_envs.rotations import GRIPPER_DOWN, relative_euler
from drift_envs.spaces import AGENT_POS, ActionLayout
from drift_envs.tasks.base import Task
from drift_envs.visibility import VISIBILITY_KEYS, VisibilityCounter

OBS_TYPES = ("pixels_agent_pos", "pixels", "state")
REWARD_TYPES = ("sparse", "dense")
CAMERA_MODES = ("active", "fixed")
CONTROL_SUBSTEPS = 20  # 1 ms physics steps per 50 Hz control step
START_SETTLE_STEPS = 400  # IK steps to settle the start pose, once per env


class MVSEnv(gym.Env[dict, np.ndarray]):
    """Manipulation with viewpoint selection, for any :class:`Task` (see the task envs).

    ## Version History

    The registered environments keep their own histories (``PickPlaceEnv``,
    ``MicrowaveEnv``). What changed here, for every task:

    * drift-mvs 0.1.0: initial release.
    * drift-mvs 0.2.0: the action spaces are objects (``env.actions``,
      :mod:`drift_envs.action_spaces`) and ``action_layout`` is read-only;
      ``command_targets(physical)`` became ``env.actions.ik_targets(physical)``. New:
      ``render_camera``, ``keywords``, ``check_keywords``. Unknown keywords raise
      :class:`drift_envs.errors.UnknownKeywordError`; ``ik_backend`` and ``render_quality`` are
      checked before the scene is built.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        task: Task,
        *,
        obs_type: str = "pixels_agent_pos",
        action_space: str = "reduced_ee",
        width: int = 96,
        height: int = 96,
        render_mode: str | None = None,
        render_width: int = 640,
        render_height: int = 480,
        render_quality: str = "fast",
        reward_type: str = "sparse",
        ik_backend: str = "mink",
        look_at_offset: Sequence[float] = (0.0, 0.0, 0.0),
        visibility: bool | None = None,
        camera: str = "active",
    ):
        if not isinstance(task, Task):
            raise InvalidArgumentError(f"task must be a drift_envs Task, got {type(task).__name__}")
        self.task = task
        self.obs_type = check_choice("obs_type", obs_type, OBS_TYPES)
        check_choice("action_space", action_space, tuple(ACTION_SPACES))
        self.width = check_positive_int("width", width)
        self.height = check_positive_int("height", height)
        self.render_width = check_positive_int("render_width", render_width)
        self.render_height = check_positive_int("render_height", render_height)
        if render_mode is not None:
            check_choice("render_mode", render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.render_quality = check_choice("render_quality", render_quality, QUALITIES)
        self.reward_type = check_choice("reward_type", reward_type, REWARD_TYPES)
        self.ik_backend_name = check_choice("ik_backend", ik_backend, IK_BACKENDS)
        self.look_at_offset = np.asarray(look_at_offset, dtype=float)
        #: "active": the action moves the camera; "fixed": it stays where it starts.
        self.camera = check_choice("camera", camera, CAMERA_MODES)
        if visibility is not None and not isinstance(visibility, bool):
            raise InvalidArgumentError(
                f"visibility must be True, False or None (on with pixel observations), "
                f"got {visibility!r}"
            )
        #: Whether info carries ``object_pixels`` and ``target_pixels``.
        self.visibility = self.obs_type != "state" if visibility is None else visibility

        self._build_models()
        # Heights are bounded relative to the rails' base (a counter task raises them).
        rail_height = task.rails.rail_height
        self.actions: ActionSpace = make_action_space(action_space, self.model, rail_height)
        self.agent_pos_layout: ActionLayout = AGENT_POS.raised(rail_height)
        self._build_ik(look_at_offset)
        self._index_model()
        self.action_space = spaces.Box(-1.0, 1.0, (self.actions.dim,), np.float32)
        self.observation_space = self._make_observation_space()

        prepare_model_for_rendering(
            self.model,
            render_quality,
            [(self.width, self.height), (self.render_width, self.render_height)],
        )
        # Renderers (each with its own OpenGL context) are made on first use, in the process
        # that renders: an env built in a parent and used in a forked worker (Gymnasium's
        # async vector env) must not inherit a context.
        self._views: dict[tuple[str, int, int], CameraView] = {}
        self._visibility: VisibilityCounter | None = None
        if self.visibility:
            groups = {key: getattr(task, attr) for key, attr in VISIBILITY_KEYS.items()}
            for key, attr in VISIBILITY_KEYS.items():
                if not groups[key]:
                    raise InvalidArgumentError(
                        f"visibility=True needs {type(task).__name__}.{attr} (the geoms "
                        f"counted in info[{key!r}]), which is empty"
                    )
            self._visibility = VisibilityCounter(
                self.model, scene.CAMERA_NAME, self.width, self.height, groups
            )

        self._warnings = np.zeros(mujoco.mjtWarning.mjNWARNING.value, dtype=np.int64)
        self._broken: str | None = None

    @classmethod
    def keywords(cls) -> tuple[str, ...]:
        """The keyword arguments the environment takes (those of ``gym.make(id, ...)``)."""
        parameters = inspect.signature(MVSEnv.__init__).parameters.values()
        return tuple(sorted(p.name for p in parameters if p.kind is p.KEYWORD_ONLY))

    @classmethod
    def check_keywords(cls, kwargs: Mapping[str, Any]) -> dict[str, Any]:
        """``kwargs`` as a dict, or :class:`drift_envs.errors.UnknownKeywordError` naming the
        keywords that are not ours and listing the valid ones."""
        return check_keywords(cls.__name__, kwargs, cls.keywords())

    # ------------------------------------------------------------------------ building

    def _build_models(self) -> None:
        """Two models from one spec: the simulation model, and the robot model for the IK
        (the same without the task's movable objects)."""
        task = self.task
        spec = scene.build_spec(task.scene_xml, task.rails)
        self.model = spec.compile()
        self.robot_model = scene.robot_spec(spec, task.ik_excluded_bodies).compile()
        self.data = mujoco.MjData(self.model)
        task.bind(self.model)
        self.control_dt = CONTROL_SUBSTEPS * self.model.opt.timestep

    def _build_ik(self, look_at_offset: Sequence[float]) -> None:
        """The IK, and the start pose it settles into (once per env)."""
        task = self.task
        self.ik = make_ik_backend(
            self.ik_backend_name,
            self.robot_model,
            posture=task.posture,
            look_at_offset=look_at_offset,
            dt=self.control_dt,
        )
        start = task.start_targets()
        self.start_q = self.ik.settle(start, steps=START_SETTLE_STEPS)
        self.start_camera_pos = np.array(start.camera_pos, dtype=float)
        self.start_camera_pos.setflags(write=False)
        # From here on the posture task keeps the arms near their start shape.
        self.ik.set_posture(self.start_q)
        self.start_opening = float(start.opening)

    def _index_model(self) -> None:
        m = self.model
        self._q_idx = scene.joint_qpos_indices(m, scene.ROBOT_JOINTS)
        self._robot_act = scene.joint_actuator_indices(m, scene.ROBOT_JOINTS)
        gain = m.actuator_gainprm[self._robot_act, 0]
        self._servo_lead = -m.actuator_biasprm[self._robot_act, 2] / gain  # kv / kp
        self._finger_q = scene.joint_qpos_indices(m, scene.FINGER_JOINTS)
        self._finger_act = scene.joint_actuator_indices(m, scene.FINGER_JOINTS)
        self._tcp = m.site(scene.TCP_SITE).id
        self._camera_site = m.site(scene.CAMERA_SITE).id

    @property
    def action_layout(self) -> ActionLayout:
        """Names and physical bounds of the action's dimensions (``actions.layout``)."""
        return self.actions.layout

    # ----------------------------------------------------------------------------- spaces

    def _make_observation_space(self) -> spaces.Dict:
        agent_pos = spaces.Box(-np.inf, np.inf, (self.agent_pos_layout.dim,), np.float32)
        pixels = spaces.Dict(
            {scene.CAMERA_NAME: spaces.Box(0, 255, (self.height, self.width, 3), np.uint8)}
        )
        if self.obs_type == "pixels_agent_pos":
            return spaces.Dict({"pixels": pixels, "agent_pos": agent_pos})
        if self.obs_type == "pixels":
            return spaces.Dict({"pixels": pixels})
        state = spaces.Box(-np.inf, np.inf, (self.task.environment_state_size,), np.float32)
        return spaces.Dict({"agent_pos": agent_pos, "environment_state": state})

    # ------------------------------------------------------------------------ measurement

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured gripper TCP position (3,) and orientation (3, 3), world frame."""
        d = self.data
        return d.site_xpos[self._tcp].copy(), d.site_xmat[self._tcp].reshape(3, 3).copy()

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured camera position (3,) and orientation (3, 3; MuJoCo camera convention)."""
        d = self.data
        return (
            d.site_xpos[self._camera_site].copy(),
            d.site_xmat[self._camera_site].reshape(3, 3).copy(),
        )

    def opening(self) -> float:
        """Measured distance between the finger pads (m)."""
        return float(self.data.qpos[self._finger_q].sum())

    def robot_q(self) -> np.ndarray:
        """Measured robot joint vector (16,), layout :data:`drift_envs.scene.ROBOT_JOINTS`."""
        return self.data.qpos[self._q_idx].copy()

    def agent_pos_physical(self) -> np.ndarray:
        """Measured reduced-action layout in physical units (10,)."""
        tcp_pos, tcp_rot = self.tcp_pose()
        cam_pos, _ = self.camera_pose()
        euler = relative_euler(tcp_rot, GRIPPER_DOWN)
        return np.concatenate([tcp_pos, euler, cam_pos, [self.opening()]])

    # ------------------------------------------------------------------------- gym API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict, dict]:
        super().reset(seed=seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._q_idx] = self.start_q
        d.ctrl[self._robot_act] = self.start_q
        d.qpos[self._finger_q] = 0.5 * self.start_opening
        d.ctrl[self._finger_act] = 0.5 * self.start_opening
        self.ik.reset(self.start_q)
        self.task.reset(m, d, self.np_random)
        mujoco.mj_forward(m, d)
        self._warnings[:] = d.warning.number
        self._broken = None
        self._check_simulation()
        return self._observation(), self._info(self.task.is_success(m, d))

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        if self._broken is not None:
            raise SimulationUnstableError(
                f"the simulation became unstable earlier ({self._broken}); call reset()"
            )
        normalised = self._validate_action(action)
        self._apply(self.action_layout.to_physical(normalised))
        m, d = self.model, self.data
        mujoco.mj_step(m, d, nstep=CONTROL_SUBSTEPS)
        self._check_simulation()
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        success = self.task.is_success(m, d)
        if success:
            reward = 1.0
        elif self.reward_type == "dense":
            reward = float(self.task.dense_reward(m, d))
        else:
            reward = 0.0
        return self._observation(), reward, success, False, self._info(success)

    def render(self) -> np.ndarray | None:
        """The fixed third-person ``overview`` camera at render_width x render_height."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return self.render_camera(scene.OVERVIEW_CAMERA, self.render_width, self.render_height)

    def render_viewpoint(self) -> np.ndarray:
        """The arm camera's image of the current state, width x height (the pixel obs)."""
        return self.render_camera(scene.CAMERA_NAME, self.width, self.height)

    def render_camera(self, camera: str, width: int, height: int) -> np.ndarray:
        """Any camera of the scene (``"overview"``, ``"viewpoint"``) at any size, uint8
        (height, width, 3), whatever ``render_mode`` is; one renderer per camera and size,
        made on first use."""
        view = self._views.get((camera, width, height))
        if view is None:
            cameras = [self.model.camera(i).name for i in range(self.model.ncam)]
            check_choice("camera", camera, cameras)
            width = check_positive_int("width", width)
            height = check_positive_int("height", height)
            ensure_offscreen_size(self.model, width, height)
            view = CameraView(self.model, camera, width, height, self.render_quality)
            self._views[camera, width, height] = view
        return view.render(self.data)

    def state_observation(self) -> dict[str, np.ndarray]:
        """``agent_pos`` and ``environment_state`` of the current state (whatever ``obs_type``
        is): what a recorder stores next to the pixels."""
        return {
            "agent_pos": self._agent_pos(),
            "environment_state": self.task.environment_state(self.model, self.data).astype(
                np.float32
            ),
        }

    def visible_pixels(self) -> dict[str, int]:
        """``object_pixels`` and ``target_pixels`` of the current state: how many pixels of
        the ``viewpoint`` image (at the observation's size, occlusion counted) show the
        task's object and its target. Needs ``visibility`` on."""
        if self._visibility is None:
            raise InvalidArgumentError(
                "visible_pixels() needs the env made with visibility=True (the default with "
                "pixel observations)"
            )
        return self._visibility.count(self.data)

    def _info(self, success: bool) -> dict[str, Any]:
        info: dict[str, Any] = {"is_success": success}
        if self._visibility is not None:
            info.update(self._visibility.count(self.data))
        return info

    def _agent_pos(self) -> np.ndarray:
        return self.agent_pos_layout.to_normalised(self.agent_pos_physical()).astype(np.float32)

    def __getstate__(self) -> dict[str, Any]:
        # Renderers hold OpenGL contexts, which do not pickle; a copy makes its own on first use.
        state = self.__dict__.copy()
        state["_views"] = {}
        return state  # the visibility counter drops its renderer when pickled

    def close(self) -> None:
        for view in self._views.values():
            view.close()
        self._views.clear()
        if self._visibility is not None:
            self._visibility.close()

    # --------------------------------------------------------------------------- inside

    def _validate_action(self, action: Any) -> np.ndarray:
        """Reject malformed actions with a ValueError; clip finite values to [-1, 1]."""
        try:
            arr = np.asarray(action)
        except (TypeError, ValueError) as exc:
            raise InvalidActionError(f"action could not be read as an array: {exc}") from exc
        if arr.dtype.kind not in "fiu":
            raise InvalidActionError(
                f"action must hold real numbers (float or int), got dtype {arr.dtype}"
            )
        expected = (self.action_layout.dim,)
        if arr.shape != expected:
            raise InvalidActionError(
                f"action for action_space={self.action_layout.name!r} must have shape "
                f"{expected}, got {arr.shape}"
            )
        arr = arr.astype(np.float64)
        bad = ~np.isfinite(arr)
        if bad.any():
            names = [f"{self.action_layout.labels[i]}={arr[i]}" for i in np.flatnonzero(bad)]
            raise InvalidActionError(f"action has non-finite entries: {', '.join(names)}")
        return np.clip(arr, -1.0, 1.0)

    def _apply(self, physical: np.ndarray) -> None:
        """Send the servos the targets of a physical action (:mod:`drift_envs.action_spaces`);
        with ``camera="fixed"`` its camera part first held at the start."""
        if self.camera == "fixed":
            physical = self.actions.hold_camera(physical, self)
        servo = self.actions.servo_targets(physical, self.ik)
        q = servo.q
        if servo.velocity is not None:
            # Velocity feed-forward: a position servo's damping term -kv * qdot drags it
            # (kv / kp) * velocity behind a moving target; shifting the target by that amount
            # makes the servo a PD controller tracking the IK's position *and* velocity.
            q = q + self._servo_lead * servo.velocity
        self.data.ctrl[self._robot_act] = q
        self.data.ctrl[self._finger_act] = 0.5 * servo.opening

    def _check_simulation(self) -> None:
        """Raise on any new MuJoCo warning or non-finite state; never reset silently."""
        d = self.data
        counts = d.warning.number.astype(np.int64)
        new = np.flatnonzero(counts > self._warnings)
        self._warnings[:] = counts
        problems = [mujoco.mjtWarning(int(i)).name for i in new]
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            problems.append("non-finite qpos/qvel")
        if problems:
            self._broken = f"{', '.join(problems)} at t={d.time:.3f} s"
            raise SimulationUnstableError(
                f"MuJoCo reported {self._broken}; the state is kept as it is, call reset()"
            )

    def _observation(self) -> dict:
        obs: dict[str, Any] = {}
        if self.obs_type != "state":
            obs["pixels"] = {scene.CAMERA_NAME: self.render_viewpoint()}
        if self.obs_type == "pixels_agent_pos":
            obs["agent_pos"] = self._agent_pos()
        elif self.obs_type == "state":
            obs.update(self.state_observation())
        return obs
