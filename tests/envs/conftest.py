"""Shared helpers for the environment tests."""

from __future__ import annotations

import pytest

from drift_envs.tasks.pick_place import PickPlaceEnv


@pytest.fixture
def state_env():
    env = PickPlaceEnv(obs_type="state")
    yield env
    env.close()
