"""The expert keeps control for exactly ``takeover_steps`` steps once the gate fires, then the
learner re-plans: a real gated rollout in which the gate fires exactly once."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from drift_policy.dagger import ExpertGate, RolloutConfig, run_rollout
from tests.dagger.helpers import PeekingExpert

NAMES = {"agent_pos": "agent_pos", "environment_state": "environment_state"}


class StepCount(gym.Wrapper):
    """Counts the steps of the current episode."""

    def reset(self, **kwargs):
        self.steps = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        self.steps += 1
        return self.env.step(action)


@pytest.mark.parametrize(("takeover_steps", "fire_at_call"), [(16, 10), (5, 1), (1, 30)])
def test_the_expert_acts_exactly_takeover_steps_after_one_firing(takeover_steps, fire_at_call):
    env = StepCount(gym.make("DriftMVS-PickPlace-v0", obs_type="state", max_episode_steps=90))
    expert = PeekingExpert(env)
    calls: list[int] = []  # the step at which the learner planned

    def actor(obs: dict[str, np.ndarray]) -> np.ndarray:
        # One-step chunks that are exactly the expert's next action, except once: then the
        # learner's target is 1.0 (normalised units) off in x, and only the distance test
        # (0.5) can tell, so the gate fires exactly there.
        calls.append(env.steps)
        action = expert.peek().copy()
        if len(calls) == fire_at_call:
            action[0] += 1.0 if action[0] < 0 else -1.0
        return action[None, None]

    config = RolloutConfig(
        obs_names=NAMES,
        obs_horizon=2,
        gate=ExpertGate(cos_threshold=None, distance_threshold=0.5),
        takeover_steps=takeover_steps,
    )
    episode = run_rollout(env, 7, "gated", config, actor=actor, expert=expert)
    env.close()
    assert len(episode) == 90
    fired = calls[fire_at_call - 1]  # the step at which the gate fired
    expected = np.zeros(90, dtype=bool)
    expected[fired : fired + takeover_steps] = True
    np.testing.assert_array_equal(episode.is_expert_label, expected)
    assert episode.expert_labels == takeover_steps
    assert episode.attrs["interventions"] == 1 and episode.attrs["fired_by_distance"] == 1
    # Every learner step was checked once, and the firing step too.
    assert episode.attrs["gate_checks"] == 90 - takeover_steps + 1
    # The learner planned at every step it acted, and first again right after the take-over.
    assert calls == [t for t in range(90) if not expected[t] or t == fired]
    assert fired + takeover_steps in calls
