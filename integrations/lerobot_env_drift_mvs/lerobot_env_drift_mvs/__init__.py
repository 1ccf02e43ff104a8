"""The DriftMVS environments as a LeRobot environment type (``--env.type=drift_mvs``).

Importing this module registers :class:`DriftMVSEnv` with LeRobot's ``EnvConfig`` registry;
LeRobot's scripts import it themselves (third-party plugins named ``lerobot_env_*``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

import drift_envs
from drift_envs.mvs_env import OBS_TYPES
from drift_envs.scene import CAMERA_NAME

__all__ = ["DriftMVSEnv"]

ACTION_DIM = 10  # the reduced end-effector action (the environments' default action space)
AGENT_POS_DIM = 10
ENVIRONMENT_STATE_DIM = 16
CONTROL_FPS = 50  # 20 physics steps of 1 ms per action


@EnvConfig.register_subclass("drift_mvs")
@dataclass
class DriftMVSEnv(EnvConfig):
    """A DriftMVS task for ``lerobot-eval`` and ``lerobot-train``'s evaluations."""

    task: str | None = "DriftMVS-PickPlace-v0"
    fps: int = CONTROL_FPS
    episode_length: int = drift_envs.MAX_EPISODE_STEPS
    obs_type: str = "pixels_agent_pos"
    observation_height: int = 96
    observation_width: int = 96
    ik_backend: str = "mink"
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
            f"pixels/{CAMERA_NAME}": f"{OBS_IMAGES}.{CAMERA_NAME}",
        }
    )

    def __post_init__(self) -> None:
        if self.task not in drift_envs.ENV_IDS:
            raise ValueError(f"env.task must be one of {drift_envs.ENV_IDS}, got {self.task!r}")
        if self.obs_type not in OBS_TYPES:
            raise ValueError(f"env.obs_type must be one of {OBS_TYPES}, got {self.obs_type!r}")
        if self.fps != CONTROL_FPS:
            raise ValueError(
                f"env.fps must be {CONTROL_FPS} (the environments' control rate), got {self.fps}"
            )
        image = (self.observation_height, self.observation_width, 3)
        if self.obs_type != "state":
            self.features[f"pixels/{CAMERA_NAME}"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=image
            )
        if self.obs_type != "pixels":
            self.features["agent_pos"] = PolicyFeature(
                type=FeatureType.STATE, shape=(AGENT_POS_DIM,)
            )
        if self.obs_type == "state":
            self.features["environment_state"] = PolicyFeature(
                type=FeatureType.ENV, shape=(ENVIRONMENT_STATE_DIM,)
            )

    @property
    def package_name(self) -> str:
        return "drift_envs"  # importing it registers the Gymnasium ids

    @property
    def gym_id(self) -> str:
        return str(self.task)

    @property
    def gym_kwargs(self) -> dict:
        return {
            "obs_type": self.obs_type,
            "width": self.observation_width,
            "height": self.observation_height,
            "ik_backend": self.ik_backend,
            "max_episode_steps": self.episode_length,
        }
