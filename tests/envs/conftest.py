"""Shared helpers for the environment tests."""

from __future__ import annotations

import pytest

from drift_envs.tasks.pick_place import PickPlaceEnv
from tests.envs.helpers import IK_BACKENDS, make_env


@pytest.fixture
def state_env():
    env = PickPlaceEnv(obs_type="state")
    yield env
    env.close()


@pytest.fixture(params=IK_BACKENDS)
def backend_env(request):
    """A state-observation env with each IK backend (placo: when the extra is installed)."""
    env = make_env(request.param)
    yield env
    env.close()
