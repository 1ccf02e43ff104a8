"""DRIFT-DAgger with LeRobot's DiffusionPolicy as the learner (drift_policy.dagger.lerobot):
a real run on pick and place (demonstrations, bootstrapping, an online rollout with the gate,
the rank lowered at the switch), then the result handed to LeRobot's own loader."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from tests.lerobot.lerobot_helpers import rel_err, require_lerobot, state_policy

require_lerobot()

import torch  # noqa: E402
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: E402
from torch import nn  # noqa: E402

import drift_envs  # noqa: E402
import drift_policy as dp  # noqa: E402
from drift_envs.data import EpisodeDataset, collect_expert_episodes  # noqa: E402
from drift_policy.dagger import DaggerConfig, DaggerRunner, read_metrics  # noqa: E402
from drift_policy.dagger.lerobot import LeRobotLearner  # noqa: E402
from drift_policy.exceptions import PolicyInputError  # noqa: E402

pytestmark = pytest.mark.lerobot
OBS_NAMES = {"observation.state": "agent_pos", "observation.environment_state": "environment_state"}


def _state_env(steps=60):
    return gym.make("DriftMVS-PickPlace-v0", obs_type="state", max_episode_steps=steps)


def test_the_learner_refuses_other_policies_and_unfitted_statistics():
    with pytest.raises(PolicyInputError, match="DiffusionPolicy"):
        LeRobotLearner(nn.Linear(2, 2))  # type: ignore[arg-type]
    learner = LeRobotLearner(state_policy())
    obs = {
        "observation.state": torch.zeros(1, 2, 10),
        "observation.environment_state": torch.zeros(1, 2, 16),
    }
    with pytest.raises(PolicyInputError, match="fit_normalizer"):
        learner.predict_action(obs)


@pytest.mark.slow
def test_drift_dagger_trains_lerobots_policy_and_lerobot_loads_the_result(tmp_path):
    torch.manual_seed(0)  # LeRobot's loss draws from torch's global generator
    env = _state_env()
    demos = EpisodeDataset.create(
        tmp_path / "demos.zarr", env_id="DriftMVS-PickPlace-v0", env_kwargs={"obs_type": "state"}
    )
    collect_expert_episodes(_state_env(500), demos, 2, progress=False)
    online = EpisodeDataset.create(tmp_path / "online.zarr", env_id="DriftMVS-PickPlace-v0")
    learner = LeRobotLearner(state_policy(down_dims=(32, 64, 128)))
    config = DaggerConfig(
        algo="drift-dagger",
        offline_epochs=2,
        online_iterations=1,
        batch_size=16,
        lr=1e-3,
        r_min=16,
        eval_every=0,
        eval_episodes=1,
        eval_after_offline=False,
        takeover_steps=16,
    )
    runner = DaggerRunner(
        config, learner, env, drift_envs.make_expert(env), demos, online, OBS_NAMES,
        tmp_path / "run", adapt=LeRobotLearner.ADAPT, progress=False,
    )  # fmt: skip
    summary = runner.run()
    records = list(read_metrics(tmp_path / "run" / "metrics.jsonl"))
    assert [r["stage"] for r in records] == ["offline", "offline", "online"]
    assert all(np.isfinite(r["loss"]) for r in records)
    unet = learner.policy.diffusion.unet
    assert summary["final_rank"] == 16
    assert max(rank for rank, _ in dp.ranks(unet).values()) == 16
    assert len(online) == 1  # the online rollout was recorded

    # the statistics are the demonstrations' (actions to [-1, 1])
    actions = demos.concatenate("actions")
    np.testing.assert_allclose(learner.dataset_stats()["action"]["min"], actions.min(0), atol=1e-6)

    # handed to LeRobot: a plain from_pretrained computes the trained U-Net
    learner.save_pretrained(tmp_path / "policy")
    loaded = DiffusionPolicy.from_pretrained(tmp_path / "policy")
    x, t, cond = torch.randn(2, 16, 10), torch.tensor([1, 60]), torch.randn(2, 52)
    with torch.no_grad():
        assert rel_err(loaded.diffusion.unet(x, t, cond), unet(x, t, cond)) < 1e-5
    assert (tmp_path / "policy" / "policy_preprocessor.json").exists()
    env.close()
