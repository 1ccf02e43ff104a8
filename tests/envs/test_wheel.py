"""The wheel ships the MJCF: a non-editable install in a fresh venv works from elsewhere."""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

CHECK = """
import gymnasium as gym
import drift_envs
from drift_envs.assets import asset_dir
env = gym.make("drift_envs:DriftMVS-PickPlace-v0", obs_type="state")
obs, _ = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
microwave = gym.make("drift_envs:DriftMVS-Microwave-v0", obs_type="state")
print("MICROWAVE", microwave.reset(seed=0)[0]["environment_state"].shape)
print("ASSETS", asset_dir())
print("SHAPE", obs["agent_pos"].shape)
import sys
print("TORCH", "torch" in sys.modules)
"""


@pytest.mark.slow
def test_wheel_installs_and_runs_from_another_directory(tmp_path):
    wheel_dir = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheel_dir), str(REPO)],
        check=True,
        timeout=600,
    )
    (wheel,) = wheel_dir.glob("drift_mvs-*.whl")  # the distribution drift-mvs
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    # Base dependencies only (no torch: drift_envs must not need it); pip's cache is reused.
    subprocess.run([str(python), "-m", "pip", "install", "-q", str(wheel)], check=True, timeout=900)
    workdir = tmp_path / "elsewhere"
    workdir.mkdir()
    clean_env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    out = subprocess.run(
        [str(python), "-c", CHECK],
        cwd=workdir,
        env=clean_env,
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    ).stdout
    lines = dict(line.split(" ", 1) for line in out.strip().splitlines())
    assets = Path(lines["ASSETS"])
    assert "site-packages" in assets.parts and assets.parts[-2:] == ("_assets", "xarm7_dual")
    assert lines["SHAPE"] == "(10,)"
    assert lines["MICROWAVE"] == "(10,)"
    assert lines["TORCH"] == "False"
