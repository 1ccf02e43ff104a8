"""evaluate(): per-seed outcomes in seed order, whatever the vector env's width, including a
last wave that the seeds do not fill; the task-duration statistics of the result."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import drift_envs
from drift_policy.dagger import EvalResult, evaluate

NAMES = {"agent_pos": "agent_pos", "environment_state": "environment_state"}
CAP = 130  # steps: the expert needs 124, 132 and 122 on the seeds below


class WithExpert(gym.Wrapper):
    """An env with its own scripted expert, reset with it."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.expert = drift_envs.make_expert(env)

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.expert.reset()
        return out


def _vector(n: int) -> gym.vector.SyncVectorEnv:
    def make() -> gym.Env:
        return WithExpert(
            gym.make("DriftMVS-PickPlace-v0", obs_type="state", max_episode_steps=CAP)
        )

    return gym.vector.SyncVectorEnv([make for _ in range(n)])


def _expert_actor(envs: gym.vector.SyncVectorEnv):
    """Each sub-env's expert, one step at a time (a learner that acts like the expert)."""

    def act(obs: dict[str, np.ndarray]) -> np.ndarray:
        assert obs["agent_pos"].shape == (envs.num_envs, 2, 10)
        return np.stack([env.expert.act() for env in envs.envs])[:, None]

    return act


def _alone(seed: int) -> tuple[bool, int]:
    """The expert's outcome on one seed, stepped by hand."""
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state", max_episode_steps=CAP)
    expert = drift_envs.make_expert(env)
    env.reset(seed=seed)
    expert.reset()
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, info = env.step(expert.act())
        steps, done = steps + 1, terminated or truncated
    env.close()
    return bool(info["is_success"]), steps


def test_partial_last_wave_gives_each_seed_its_own_outcome():
    seeds = [6, 200_002, 8]
    expected = [_alone(s) for s in seeds]
    # The seeds are informative: a failure at the cap among successes of other lengths.
    assert len({d for _, d in expected}) == 3 and {ok for ok, _ in expected} == {True, False}
    for width in (2, 1, 4):  # a half-full last wave, one at a time, one wave with spares
        envs = _vector(width)
        result = evaluate(envs, _expert_actor(envs), seeds, NAMES, obs_horizon=2)
        envs.close()
        assert result.seeds == tuple(seeds)
        assert list(zip(result.successes, result.durations, strict=True)) == expected, width


def test_duration_statistics_over_all_and_over_successes():
    result = EvalResult(
        seeds=(1, 2, 3, 4), successes=(True, False, True, True), durations=(100, 500, 200, 300)
    )
    assert result.success_rate == 0.75
    assert result.duration_all.mean == 275.0 and result.duration_all.episodes == 4
    assert result.duration_all.std == pytest.approx(np.sqrt(87_500 / 3))  # sample std
    assert result.duration_success.mean == 200.0 and result.duration_success.std == 100.0
    none = EvalResult(seeds=(1,), successes=(False,), durations=(500,))
    assert none.duration_success.mean is None and none.duration_success.std is None
    assert none.duration_all.mean == 500.0 and none.duration_all.std is None
