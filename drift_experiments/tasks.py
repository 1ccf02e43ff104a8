"""The tasks a run trains on, from two simulators: the MVS tasks of ``drift_envs`` (MuJoCo 4)
and robosuite's Lift and Can (the ``robosuite_drift`` integration, which needs robosuite 1.5
and MuJoCo 3.3, so it lives in its own environment, ``make venv-robosuite``).

Each function here answers for one task name what the rest of the application needs: the
env id, the env, its expert, the version its demonstrations are cached under, the camera of
its pixel observations and where ``agent_pos`` holds the gripper's measured opening. A
simulator is imported only when one of its tasks is used: the MVS venv never imports
robosuite, and the robosuite venv runs its tasks without building an MVS scene.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import gymnasium as gym

#: drift_envs' tasks (drift_envs.TASKS) and robosuite_drift's (robosuite_drift.TASKS), written
#: out so that naming a task imports neither (a test keeps them equal).
MVS_TASKS = ("pick_place", "microwave", "occluded")
ROBOSUITE_TASKS = ("lift", "can")
TASKS = MVS_TASKS + ROBOSUITE_TASKS

ROBOSUITE_HINT = (
    "the robosuite tasks need robosuite 1.5 and MuJoCo 3.3, in their own environment: "
    "make venv-robosuite, then run with .venv-robosuite/bin/python"
)


def check_task(task: str) -> str:
    if task not in TASKS:
        raise ValueError(f"no task {task!r}; the tasks are {list(TASKS)}")
    return task


def is_robosuite(task: str) -> bool:
    return check_task(task) in ROBOSUITE_TASKS


def _robosuite_drift() -> Any:
    try:
        import robosuite_drift
    except ImportError as error:
        raise ImportError(f"{ROBOSUITE_HINT} ({error})") from error
    return robosuite_drift


def env_id(task: str) -> str:
    """The Gymnasium id of ``task``."""
    if is_robosuite(task):
        return _robosuite_drift().TASKS[task]
    import drift_envs

    return drift_envs.TASKS[task]


def make_env(task: str, **kwargs: Any) -> gym.Env:
    """``gym.make`` of the task with ``kwargs``."""
    import gymnasium as gym

    return gym.make(env_id(task), **kwargs)


def make_expert(task: str, env: gym.Env) -> Any:
    """The task's scripted expert acting in ``env`` (``reset()``, ``act()``)."""
    if is_robosuite(task):
        return _robosuite_drift().make_expert(env)
    import drift_envs

    return drift_envs.make_expert(env)


def env_version(task: str) -> str:
    """The part of a demonstration cache's name that a new version of the task's
    environments changes: ``envsVERSION`` (drift_envs), ``robosuiteVERSION`` (robosuite_drift)."""
    if is_robosuite(task):
        return f"robosuite{_robosuite_drift().__version__}"
    import drift_envs

    return f"envs{drift_envs.__version__}"


def camera(task: str) -> str:
    """The camera of the task's pixel observations (``pixels/<camera>``)."""
    return "agentview" if is_robosuite(task) else "viewpoint"


def opening_index(task: str) -> int:
    """Where ``agent_pos`` holds the gripper's measured opening (the action has
    ``agent_pos``'s layout, its gripper command at the same index)."""
    if is_robosuite(task):
        from robosuite_drift.env import GRIPPER

        return GRIPPER
    from drift_envs.spaces import AGENT_POS

    return AGENT_POS.labels.index("opening")


def check_settings(task: str, camera_mode: str) -> None:
    """Refuse what a task's environments do not have: the fixed-camera control is the MVS
    arm camera's (robosuite's agentview camera never moves)."""
    if is_robosuite(task) and camera_mode != "active":
        raise ValueError(
            f"--camera {camera_mode} is the MVS arm camera's control; the robosuite task "
            f"{task!r} has a fixed camera already (leave --camera at active)"
        )
