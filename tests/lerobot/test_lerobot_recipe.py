"""The LeRobot recipe end to end: our demonstrations exported, LeRobot's DiffusionPolicy
trained with DRIFT (examples/lerobot_drift.py), saved, reloaded by a plain from_pretrained,
and evaluated on our environment by lerobot-eval through the lerobot_env_drift_mvs plugin."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.lerobot.lerobot_helpers import load_example, rel_err, require_lerobot

require_lerobot()

import gymnasium as gym  # noqa: E402
import torch  # noqa: E402
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: E402

from drift_envs.data import EpisodeDataset, collect_expert_episodes  # noqa: E402
from drift_envs.data.lerobot import export_lerobot  # noqa: E402

pytestmark = [pytest.mark.lerobot, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("recipe")
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state")
    demos = EpisodeDataset.create(
        tmp / "demos.zarr", env_id="DriftMVS-PickPlace-v0", env_kwargs={"obs_type": "state"}
    )
    collect_expert_episodes(env, demos, 2, progress=False)
    env.close()
    export_lerobot(demos, tmp / "ds", "local/recipe")
    recipe = load_example("lerobot_drift")
    settings = recipe.Settings(
        dataset_root=str(tmp / "ds"),
        repo_id="local/recipe",
        out=str(tmp / "policy"),
        epochs=3,
        batch_size=16,
        down_dims=(32, 64, 128),
        horizon=16,
        decay="linear",
    )
    return settings, recipe.main(settings)


def settings_schedule(settings, policy):
    return load_example("lerobot_drift").rank_schedule(settings, policy.diffusion.unet)


def test_the_recipe_lowers_the_rank_and_its_saved_policy_loads_plainly(trained):
    settings, result = trained
    history = result["history"]
    schedule = settings_schedule(settings, result["policy"])
    assert [h["rank"] for h in history] == [schedule.rank_at(e) for e in range(settings.epochs)]
    assert history[-1]["rank"] < history[0]["rank"]
    assert history[-1]["trainable"] < history[0]["trainable"]
    loaded = DiffusionPolicy.from_pretrained(settings.out)
    policy = result["policy"]
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 16, 10, generator=g)
    cond = torch.randn(2, 26 * 2, generator=g)
    t = torch.tensor([3, 50])
    with torch.no_grad():
        want = policy.diffusion.unet(x, t, global_cond=cond)
        got = loaded.diffusion.unet(x, t, global_cond=cond)
    assert rel_err(got, want) < 1e-5


def test_lerobot_eval_runs_the_saved_policy_on_our_environment(trained, tmp_path):
    settings, _ = trained
    command = shutil.which("lerobot-eval", path=str(Path(sys.executable).parent))
    assert command is not None, "lerobot-eval is not installed beside this Python"
    out = tmp_path / "eval"
    run = subprocess.run(
        [
            command,
            f"--policy.path={settings.out}",
            "--policy.device=cpu",
            "--env.type=drift_mvs",
            "--env.obs_type=state",
            "--env.episode_length=30",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=false",
            f"--output_dir={out}",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"] if "overall" in info else info["aggregated"]
    assert overall["n_episodes"] == 2
    assert 0.0 <= overall["pc_success"] <= 100.0
