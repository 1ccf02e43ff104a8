"""evaluate(): per-seed outcomes in seed order, whatever the vector env's width, including a
last wave that the seeds do not fill, with what the camera showed of the object while each
episode ran; the task-duration and in-view statistics of the result."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import drift_envs
from drift_policy.dagger import EvalResult, evaluate
from drift_policy.dagger.evaluation import IN_VIEW_PIXELS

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


def _vector(
    n: int, visibility: bool = True, env_id: str = "DriftMVS-PickPlace-v0", cap: int = CAP
) -> gym.vector.SyncVectorEnv:
    def make() -> gym.Env:
        return WithExpert(
            gym.make(env_id, obs_type="state", max_episode_steps=cap, visibility=visibility)
        )

    return gym.vector.SyncVectorEnv([make for _ in range(n)])


def _expert_actor(envs: gym.vector.SyncVectorEnv):
    """Each sub-env's expert, one step at a time (a learner that acts like the expert)."""

    def act(obs: dict[str, np.ndarray]) -> np.ndarray:
        assert obs["agent_pos"].shape == (envs.num_envs, 2, 10)
        return np.stack([env.expert.act() for env in envs.envs])[:, None]

    return act


def _alone(
    seed: int, env_id: str = "DriftMVS-PickPlace-v0", cap: int = CAP
) -> tuple[tuple[bool, int], np.ndarray]:
    """The expert's outcome on one seed, stepped by hand, and the object's pixel count in
    each observation it acted on (the reset's and every step's but the last)."""
    env = gym.make(env_id, obs_type="state", max_episode_steps=cap, visibility=True)
    expert = drift_envs.make_expert(env)
    _, info = env.reset(seed=seed)
    expert.reset()
    steps, done, pixels = 0, False, [info["object_pixels"]]
    while not done:
        _, _, terminated, truncated, info = env.step(expert.act())
        steps, done = steps + 1, terminated or truncated
        pixels.append(info["object_pixels"])
    env.close()
    return (bool(info["is_success"]), steps), np.array(pixels[:-1])


def test_partial_last_wave_gives_each_seed_its_own_outcome():
    seeds = [6, 200_002, 8]
    expected, pixels = zip(*(_alone(s) for s in seeds), strict=True)
    # The seeds are informative: a failure at the cap among successes of other lengths.
    assert len({d for _, d in expected}) == 3 and {ok for ok, _ in expected} == {True, False}
    assert len({p.sum() for p in pixels}) == 3
    in_view = [int(np.count_nonzero(p >= IN_VIEW_PIXELS)) for p in pixels]
    for width in (2, 1, 4):  # a half-full last wave, one at a time, one wave with spares
        envs = _vector(width)
        result = evaluate(envs, _expert_actor(envs), seeds, NAMES, obs_horizon=2)
        envs.close()
        assert result.seeds == tuple(seeds)
        assert list(zip(result.successes, result.durations, strict=True)) == list(expected)
        # The counts of the observations each episode acted on, none after its end (when
        # its sub-env has reset on its own while the others still run).
        assert result.view_steps == result.durations, width
        assert result.object_pixels == tuple(int(p.sum()) for p in pixels), width
        assert result.in_view_steps == tuple(in_view), width
        assert result.object_in_view == sum(in_view) / sum(result.durations)
        assert result.object_pixels_mean == sum(p.sum() for p in pixels) / sum(result.durations)
    envs = _vector(4, visibility=False)  # no counts in the info: no in-view figures
    result = evaluate(envs, _expert_actor(envs), seeds, NAMES, obs_horizon=2)
    envs.close()
    assert result.durations == tuple(d for _, d in expected)
    assert result.view_steps == (0, 0, 0)
    assert result.object_in_view is None and result.object_pixels_mean is None


def test_steps_with_the_object_hidden_are_not_in_view():
    """The occluded task hides the cube at first: the in-view share counts those steps out,
    each episode's own (two waves, the last one half full)."""
    env_id, seeds = "DriftMVS-Occluded-v0", [0, 1, 2]
    expected, pixels = zip(*(_alone(s, env_id, cap=70) for s in seeds), strict=True)
    in_view = tuple(int(np.count_nonzero(p >= IN_VIEW_PIXELS)) for p in pixels)
    assert all(0 < n < d for n, (_, d) in zip(in_view, expected, strict=True))
    envs = _vector(2, env_id=env_id, cap=70)
    result = evaluate(envs, _expert_actor(envs), seeds, NAMES, obs_horizon=2)
    envs.close()
    assert result.durations == tuple(d for _, d in expected)
    assert result.in_view_steps == in_view
    assert result.object_pixels == tuple(int(p.sum()) for p in pixels)
    assert result.object_in_view == pytest.approx(sum(in_view) / sum(result.durations))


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
    assert none.object_in_view is None


def test_in_view_share_is_over_the_steps_of_every_episode_joined():
    parts = [
        EvalResult((1,), (True,), (10,), view_steps=(10,), in_view_steps=(5,),
                   object_pixels=(300,)),
        EvalResult((2, 3), (False, True), (30, 20), view_steps=(30, 20), in_view_steps=(30, 0),
                   object_pixels=(900, 0)),
    ]  # fmt: skip
    joined = EvalResult.join(parts)
    assert joined.seeds == (1, 2, 3) and joined.in_view_steps == (5, 30, 0)
    assert joined.object_in_view == 35 / 60  # steps, not the mean of per-episode shares
    assert joined.object_pixels_mean == 1200 / 60
    uncounted = EvalResult.join([EvalResult((4,), (True,), (7,)), parts[0]])
    assert uncounted.view_steps == (0, 10) and uncounted.object_in_view == 0.5
