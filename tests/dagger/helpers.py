"""Helpers for the DAgger tests: a small policy whose loss has no randomness and a window
sampler of random episodes (for trainer tests), and a scripted expert whose next action the
learner can read before the gate compares the two; killing a run's process during its online
phase (for the resume tests)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import drift_envs
from drift_policy.dagger.windows import WindowSampler
from drift_policy.diffusion.unet import ConditionalUnet1D


class DeterministicPolicy(nn.Module):
    """A policy for the trainer whose loss has no randomness: the U-Net maps the target
    actions at a fixed timestep, conditioned on the observations, to half of themselves."""

    obs_horizon, pred_horizon, action_horizon = 2, 8, 4

    def __init__(self, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.dtype = dtype
        self.noise_net = ConditionalUnet1D(3, 2 * 4, (16, 32), 16, n_groups=8).to(dtype)

    def compute_loss(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        action = batch["action"].to(self.dtype)
        cond = batch["obs"]["state"].to(self.dtype).flatten(1)
        steps = torch.full((action.shape[0],), 10)
        return F.mse_loss(self.noise_net(action, steps, cond), 0.5 * action)


def window_sampler() -> WindowSampler:
    """Three random episodes (lengths 20, 15, 25) in the windows of DeterministicPolicy."""
    sampler = WindowSampler(2, 8, 4)
    rng = np.random.default_rng(3)
    for length in (20, 15, 25):
        sampler.add_episode(
            {"state": rng.normal(size=(length, 4))},
            rng.normal(size=(length, 3)).astype(np.float32),
            np.ones(length, dtype=bool),
        )
    return sampler


class PeekingExpert:
    """The scripted expert, with ``peek()``: the action ``act()`` will return for the
    current state, computed once (so a learner can propose exactly the expert's action)."""

    def __init__(self, env: gym.Env) -> None:
        self.inner = drift_envs.make_expert(env)
        self._next: np.ndarray | None = None
        self.acts = 0

    def reset(self) -> None:
        self.inner.reset()
        self._next = None

    def peek(self) -> np.ndarray:
        if self._next is None:
            self._next = np.asarray(self.inner.act(), dtype=np.float32).copy()
        return self._next

    def act(self) -> np.ndarray:
        action = self.peek()
        self._next = None
        self.acts += 1
        return action


def kill_during_online(
    command: list[str],
    env: dict[str, str],
    run_dir: Path,
    deadline_s: float,
    kill: Callable[[int], None] = lambda pid: os.kill(pid, signal.SIGKILL),
) -> int:
    """Start ``command`` twice, each time killing it (``kill(pid)``) shortly after its metrics
    file holds 3, then 5 lines (inside the next online iteration); how many kills landed
    (a run that finished first was not killed)."""
    kills = 0
    metrics = run_dir / "metrics.jsonl"
    for wait_lines in (3, 5):
        proc = subprocess.Popen(
            command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.monotonic() + deadline_s
        while time.monotonic() < deadline and proc.poll() is None:
            if metrics.exists() and len(metrics.read_text().splitlines()) >= wait_lines:
                break
            time.sleep(0.05)
        time.sleep(0.3)  # somewhere inside the next iteration
        if proc.poll() is None:
            kill(proc.pid)
            kills += 1
        proc.wait()
    return kills
