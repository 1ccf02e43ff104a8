"""Gated rollouts in the real pick-and-place env: who acted at each step, label accounting,
that only expert-labelled steps become training targets, and the visibility counts recorded
with each step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import drift_envs
from drift_envs.data import EpisodeDataset
from drift_envs.visibility import IN_VIEW_PIXELS, VISIBILITY_KEYS
from drift_policy.dagger import ExpertGate, RolloutConfig, WindowSampler, evaluation, run_rollout
from drift_policy.dagger.store import RECORDED_INFO

NAMES = {"agent_pos": "agent_pos", "environment_state": "environment_state"}


class LoggedExpert:
    """The scripted expert, remembering its last proposal."""

    def __init__(self, env: gym.Env) -> None:
        self.inner = drift_envs.make_expert(env)
        self.last: np.ndarray | None = None

    def reset(self) -> None:
        self.inner.reset()

    def act(self) -> np.ndarray:
        self.last = np.asarray(self.inner.act(), dtype=np.float32).copy()
        return self.last


class StepLog(gym.Wrapper):
    """Records every executed action with the expert's proposal of that step."""

    def __init__(self, env: gym.Env, expert: LoggedExpert) -> None:
        super().__init__(env)
        self.expert = expert
        self.executed: list[np.ndarray] = []
        self.proposals: list[np.ndarray | None] = []

    def reset(self, **kwargs):
        self.executed, self.proposals = [], []
        return self.env.reset(**kwargs)

    def step(self, action):
        self.executed.append(np.array(action, dtype=np.float32))
        self.proposals.append(None if self.expert.last is None else self.expert.last.copy())
        self.expert.last = None
        return self.env.step(action)


@pytest.fixture
def setup():
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state", max_episode_steps=120)
    expert = LoggedExpert(env)
    logged = StepLog(env, expert)
    # A learner that is right at the start of each chunk and stale afterwards: it plans the
    # expert's current action (a second expert instance reading the same simulator) for all
    # eight steps, so the gate lets some steps through and fires on others.
    shadow = drift_envs.make_expert(env)
    planned: list[np.ndarray] = []

    def actor(obs: dict[str, np.ndarray]) -> np.ndarray:
        assert obs["agent_pos"].shape == (1, 2, 10)
        action = np.asarray(shadow.act(), dtype=np.float32)
        planned.append(action)
        return np.repeat(action[None, None], 8, axis=1)

    yield logged, expert, actor, shadow, planned
    env.close()


def test_gated_rollout_records_who_acted_and_counts_labels(setup):
    env, expert, actor, shadow, planned = setup
    shadow.reset()
    config = RolloutConfig(
        obs_names=NAMES,
        obs_horizon=2,
        gate=ExpertGate(cos_threshold=0.9, distance_threshold=0.05),
        takeover_steps=16,
        gate_reference="agent_pos",
    )
    episode = run_rollout(env, 3, "gated", config, actor=actor, expert=expert)
    labels = episode.is_expert_label
    assert len(episode) == len(env.executed) == 120
    assert episode.actions.shape == (120, 10) and labels.shape == (120,)
    assert 0 < labels.sum() < len(episode)  # both acted
    assert episode.expert_labels == int(labels.sum())
    for t in range(len(episode)):
        # The expert proposed at every learner step and at every take-over step.
        assert env.proposals[t] is not None
        if labels[t]:
            np.testing.assert_array_equal(episode.actions[t], env.proposals[t])
        else:
            assert any(np.array_equal(episode.actions[t], p) for p in planned)
        np.testing.assert_array_equal(episode.actions[t], env.executed[t])
    # Each firing hands the expert 16 steps (the last one may be cut by the episode's end).
    starts = np.flatnonzero(labels & ~np.concatenate([[False], labels[:-1]]))
    assert episode.attrs["interventions"] >= len(starts) >= 1
    assert labels.sum() <= 16 * episode.attrs["interventions"]
    runs = np.diff(np.concatenate([[0], labels.astype(int), [0]]))
    lengths = np.flatnonzero(runs == -1) - np.flatnonzero(runs == 1)
    assert all(
        n % 16 == 0 or end == len(episode)
        for n, end in zip(lengths, np.flatnonzero(runs == -1), strict=True)
    )
    assert episode.attrs["gate_checks"] == int((~labels).sum()) + episode.attrs["interventions"]

    # Training windows from this episode: every target step is an expert label.
    sampler = WindowSampler(2, 16, 8)
    sampler.add_episode(
        {k: episode.observations[n] for k, n in NAMES.items()}, episode.actions, labels
    )
    assert len(sampler) > 0
    batch = sampler.gather(np.arange(len(sampler)))
    assert sampler.target_labels(batch["target_steps"]).all()


def test_expert_mode_labels_every_step_and_learner_mode_none():
    env = gym.make("DriftMVS-PickPlace-v0", obs_type="state", max_episode_steps=40)
    config = RolloutConfig(obs_names=NAMES, obs_horizon=2)
    expert = drift_envs.make_expert(env)
    episode = run_rollout(env, 0, "expert", config, expert=expert)
    assert len(episode) == 40 and episode.is_expert_label.all()

    def still(obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.repeat(obs["agent_pos"][:, -1:], 8, axis=1)

    learner = run_rollout(env, 0, "learner", config, actor=still)
    assert len(learner) == 40 and not learner.is_expert_label.any()
    assert learner.attrs["interventions"] == 0
    with pytest.raises(ValueError, match="needs an expert"):
        run_rollout(env, 0, "gated", config, actor=still)
    with pytest.raises(ValueError, match="mode must be"):
        run_rollout(env, 0, "teleop", config, actor=still)  # type: ignore[arg-type]
    env.close()


def test_rollouts_record_the_counts_of_the_image_each_action_was_chosen_from(tmp_path):
    """The occluded task's cube comes into view as the expert looks: the counts change along
    the rollout, and step ``t``'s are those of the state after ``t`` steps, counted afresh
    (``on_step`` runs after the reset and after every step)."""
    env = gym.make("DriftMVS-Occluded-v0", obs_type="state", visibility=True,
                   max_episode_steps=50)  # fmt: skip
    seen: list[dict[str, int]] = []
    config = RolloutConfig(obs_names=NAMES, obs_horizon=2)
    episode = run_rollout(
        env, 1, "expert", config, expert=drift_envs.make_expert(env),
        on_step=lambda e: seen.append(e.unwrapped.visible_pixels()),
    )  # fmt: skip
    assert len(episode) == 50 and len(seen) == 51
    assert set(episode.infos) == set(RECORDED_INFO)
    for key in RECORDED_INFO:
        np.testing.assert_array_equal(episode.infos[key], [counts[key] for counts in seen[:-1]])
    pixels = episode.infos["object_pixels"]
    assert pixels[0] < IN_VIEW_PIXELS <= pixels[-1]  # hidden at first, then seen
    with EpisodeDataset.create(tmp_path / "online.zarr", env_id="DriftMVS-Occluded-v0") as store:
        store.append(episode)
    np.testing.assert_array_equal(store.read(0, "info/object_pixels"), pixels)
    env.close()

    plain = gym.make("DriftMVS-PickPlace-v0", obs_type="state", max_episode_steps=5)
    learner = run_rollout(plain, 0, "learner", config, actor=lambda obs: obs["agent_pos"][:, -1:])
    assert learner.infos == {}  # a state env counts nothing
    plain.close()


def test_the_policy_side_names_the_environments_visibility_keys_and_threshold():
    """drift_policy does not import the environments: its copies must agree with them."""
    assert tuple(VISIBILITY_KEYS) == RECORDED_INFO
    assert evaluation.OBJECT_PIXELS in VISIBILITY_KEYS
    assert evaluation.IN_VIEW_PIXELS == IN_VIEW_PIXELS
