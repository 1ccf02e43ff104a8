"""Export an episode dataset (demonstrations or DAgger data) as a LeRobotDataset (v3).

Written through LeRobot's own writer (``LeRobotDataset.create``, ``add_frame``,
``save_episode``, ``finalize``), so LeRobot's loaders, training script and tools read it like
any dataset they recorded. Needs ``lerobot`` 0.6 (Python 3.12 or newer); the rest of
:mod:`drift_envs.data` does not.

One frame per step. The features, with LeRobot's names:

======================================  ==================  ==================================
LeRobot feature                         dtype, shape        from the episode dataset
======================================  ==================  ==================================
``observation.state``                   float32 (10,)       ``observations/agent_pos``
``observation.environment_state``       float32 (16,)       ``observations/environment_state``
``observation.images.<camera>``         video (H, W, 3)     ``observations/pixels/<camera>``
``action``                              float32 (A,)        ``actions``
``next.reward``                         float32 (1,)        ``rewards``
``next.success``                        bool (1,)           the episode's success, last step
``next.done``                           bool (1,)           True on the last step
``intervention``                        bool (1,)           ``is_expert_label``
======================================  ==================  ==================================

Only the observations the dataset holds are exported. The per-step ``info/...`` arrays
(``object_pixels``, ``target_pixels``: what the camera image shows of the object and target)
are not: they are measurements for analysis, not observations a LeRobot policy may use, and
LeRobot has no feature for them. ``intervention`` has the meaning
LeRobot's DAgger rollouts give it (``lerobot-rollout --strategy.type=dagger``): the frame's
action is the expert's correction rather than the policy's own. Every step of a demonstration
is the expert's, so a demonstration dataset is all True. The ``task`` of every frame is the
environment's instruction (``env.unwrapped.task.instruction``). The names of the state and
action dimensions are the environment's layout labels (``tcp_x``, ..., ``opening``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from drift_envs.data.dataset import EpisodeDataset
from drift_envs.data.episode import INFO_PREFIX
from drift_envs.errors import InvalidArgumentError, MissingDependencyError

try:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
except ImportError as exc:  # lerobot is not installed (the cause is chained)
    raise MissingDependencyError(
        "drift_envs.data.lerobot needs LeRobot 0.6 (Python 3.12 or newer), which is not "
        'installed: pip install "lerobot[dataset]>=0.6,<0.7"'
    ) from exc

#: Our observation names -> LeRobot's feature names (images: ``pixels/<camera>``).
STATE = "observation.state"
ENVIRONMENT_STATE = "observation.environment_state"
IMAGES = "observation.images"
INTERVENTION = "intervention"


def _env_facts(env_id: str, env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """What the dataset does not store but LeRobot wants: control rate, instruction, names."""
    import gymnasium as gym

    import drift_envs  # noqa: F401 (registers the environments)

    kwargs = {**env_kwargs, "obs_type": "state"}  # no renderer needed for these facts
    kwargs.pop("render_mode", None)
    env = gym.make(env_id, **kwargs)
    try:
        inner = env.unwrapped
        return {
            "fps": round(1.0 / inner.control_dt),
            "instruction": inner.task.instruction,
            "action_names": list(inner.action_layout.labels),
            "state_names": list(inner.agent_pos_layout.labels),
        }
    finally:
        env.close()


def lerobot_features(
    dataset: EpisodeDataset, use_videos: bool = True, facts: dict[str, Any] | None = None
) -> dict[str, dict]:
    """The LeRobot feature specification of ``dataset``'s steps (see the module table);
    ``facts``: what ``_env_facts`` read of its environment, where the caller has it."""
    facts = _env_facts(dataset.env_id, dataset.env_kwargs) if facts is None else facts
    schema = dataset.schema
    if "actions" not in schema:
        raise InvalidArgumentError(f"dataset {dataset.path} holds no episode to export")
    features: dict[str, dict] = {}
    for name, spec in schema.items():
        shape = tuple(spec["shape"])
        if name.startswith(INFO_PREFIX):
            continue  # the visibility counts are not exported (see the module docstring)
        if name == "observations/agent_pos":
            features[STATE] = {"dtype": "float32", "shape": shape, "names": facts["state_names"]}
        elif name == "observations/environment_state":
            features[ENVIRONMENT_STATE] = {"dtype": "float32", "shape": shape, "names": None}
        elif name.startswith("observations/pixels/"):
            camera = name.removeprefix("observations/pixels/")
            features[f"{IMAGES}.{camera}"] = {
                "dtype": "video" if use_videos else "image",
                "shape": shape,
                "names": ["height", "width", "channels"],
            }
    features["action"] = {
        "dtype": "float32",
        "shape": tuple(schema["actions"]["shape"]),
        "names": facts["action_names"],
    }
    features["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    features["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    features["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    features[INTERVENTION] = {"dtype": "bool", "shape": (1,), "names": None}
    return features


def _source_of(feature: str) -> str:
    if feature == STATE:
        return "observations/agent_pos"
    if feature == ENVIRONMENT_STATE:
        return "observations/environment_state"
    return "observations/pixels/" + feature.removeprefix(f"{IMAGES}.")


def export_lerobot(
    source: EpisodeDataset | str | os.PathLike[str],
    root: str | os.PathLike[str],
    repo_id: str,
    *,
    use_videos: bool = True,
    robot_type: str = "dual_xarm7_mvs",
) -> LeRobotDataset:
    """Write every episode of ``source`` into a new LeRobotDataset at ``root``.

    Args:
        source: an :class:`EpisodeDataset` or its path (``demos.zarr``, a run's
            ``online.zarr``).
        root: the new dataset's folder; it must not exist (LeRobot refuses to overwrite).
        repo_id: the dataset's name, ``"<user>/<name>"`` (recorded; nothing is uploaded).
        use_videos: store camera images as MP4 videos, as LeRobot records them (else PNG
            frames).
        robot_type: recorded in the dataset's ``info.json``.

    Returns:
        The finalized dataset, in write mode; open it again with
        ``LeRobotDataset(repo_id, root=root)`` to read it.
    """
    if "/" not in repo_id:
        raise InvalidArgumentError(f"repo_id must read '<user>/<name>', got {repo_id!r}")
    root = Path(root)
    if root.exists():
        raise InvalidArgumentError(f"root {str(root)!r} exists; LeRobot writes a new folder")
    dataset = source if isinstance(source, EpisodeDataset) else EpisodeDataset.open(source)
    facts = _env_facts(dataset.env_id, dataset.env_kwargs)
    features = lerobot_features(dataset, use_videos=use_videos, facts=facts)
    observed = [name for name in features if name.startswith("observation.")]
    out = LeRobotDataset.create(
        repo_id=repo_id,
        fps=facts["fps"],
        features=features,
        root=root,
        robot_type=robot_type,
        use_videos=use_videos,
    )
    for episode in dataset:
        arrays = {name: episode.read(_source_of(name)) for name in observed}
        actions = episode.read("actions").astype(np.float32)
        rewards = episode.read("rewards").astype(np.float32)
        expert = episode.read("is_expert_label")
        last = len(episode) - 1
        for t in range(len(episode)):
            frame: dict[str, Any] = {name: arrays[name][t] for name in observed}
            for name in (STATE, ENVIRONMENT_STATE):
                if name in frame:
                    frame[name] = frame[name].astype(np.float32)
            frame["action"] = actions[t]
            frame["next.reward"] = rewards[t : t + 1]
            frame["next.success"] = np.array([episode.success and t == last])
            frame["next.done"] = np.array([t == last])
            frame[INTERVENTION] = expert[t : t + 1].astype(bool)
            frame["task"] = facts["instruction"]
            out.add_frame(frame)
        out.save_episode()
    out.finalize()
    return out
