"""robosuite's Lift and Can as Gymnasium environments with scripted experts, for the DRIFT-DAgger
loop of drift-mvs (``drift_policy.dagger``).

Importing this package registers ``DriftRobosuite-Lift-v0`` and ``DriftRobosuite-Can-v0``
(500-step episodes) without importing robosuite; ``gym.make`` imports it. It needs robosuite
1.5 beside MuJoCo 3.3 (``make venv-robosuite`` builds that environment)::

    import gymnasium as gym
    import robosuite_drift

    env = gym.make("DriftRobosuite-Lift-v0")        # obs_type="state" (or "pixels_agent_pos")
    expert = robosuite_drift.make_expert(env)
    obs, info = env.reset(seed=0)
    expert.reset()
    obs, reward, terminated, truncated, info = env.step(expert.act())
"""

from __future__ import annotations

import os
import sys

import gymnasium as _gym

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    # Offscreen rendering without a display: EGL (robosuite would choose it too), and Mesa's
    # software rasteriser in the calling thread (safe in forked workers).
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("LP_NUM_THREADS", "0")

from robosuite_drift.experts import make_expert

__version__ = "0.1.0"

#: Episode length: the paper does not give its horizon; 500 steps (25 s at 20 Hz) is over
#: four times the paper's slowest expert (Can, 117 +- 56 steps).
MAX_EPISODE_STEPS = 500

#: Short task names (as drift_experiments takes them) and their env ids.
TASKS = {"lift": "DriftRobosuite-Lift-v0", "can": "DriftRobosuite-Can-v0"}

for _task, _env_id in TASKS.items():
    _gym.register(
        id=_env_id,
        entry_point="robosuite_drift.env:RobosuiteEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
        kwargs={"task": _task},
    )

__all__ = ["MAX_EPISODE_STEPS", "TASKS", "make_expert"]
