"""Training windows: every target is an expert label; padding only at an episode's ends."""

from __future__ import annotations

import numpy as np
import pytest

from drift_policy.dagger import WindowSampler, valid_window_starts

TO, TP, TA = 2, 16, 8


def _episode(labels: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Actions that encode their step index and whether the expert gave them."""
    steps = np.arange(labels.size, dtype=np.float32)
    actions = np.stack([steps, np.where(labels, 1.0, -1.0)], axis=1).astype(np.float32)
    return {"state": steps[:, None].repeat(3, axis=1)}, actions


def test_all_expert_episode_has_chi_padding():
    starts = valid_window_starts(np.ones(40, bool), TO, TP, TA)
    # From one step before the start to the last start whose targets reach at most
    # TA - 1 steps past the end: 40 + 1 + 7 - 16 + 1 windows.
    assert starts[0] == -1 and starts[-1] == 40 - TP + TA - 1
    assert starts.size == 40 + (TO - 1) + (TA - 1) - TP + 1


def test_windows_never_take_a_learner_action_as_target():
    rng = np.random.default_rng(0)
    sampler = WindowSampler(TO, TP, TA)
    episodes = []
    for length in (60, 45, 120, 30):
        labels = np.ones(length, bool)
        for _ in range(3):  # learner stretches of random length and position
            a = int(rng.integers(0, length))
            labels[a : a + int(rng.integers(1, 25))] = False
        obs, actions = _episode(labels)
        sampler.add_episode(obs, actions, labels)
        episodes.append(labels)
    every = sampler.gather(np.arange(len(sampler)))
    assert len(sampler) > 0
    assert (every["action"][..., 1] == 1.0).all()  # only expert-labelled actions as targets
    assert sampler.target_labels(every["target_steps"]).all()
    # Brute force: exactly the windows whose clamped targets are all expert steps.
    expected = 0
    for labels in episodes:
        n = labels.size
        for s in range(-(TO - 1), n - TP + TA):
            idx = np.clip(np.arange(s, s + TP), 0, n - 1)
            expected += bool(labels[idx].all())
    assert len(sampler) == expected
    # Observations of learner-driven steps may be history: some window's first observation
    # follows a learner step.
    labels_all = np.concatenate(episodes)
    first_obs = every["target_steps"][:, 0]
    assert (~labels_all[np.clip(first_obs - 1, 0, None)]).any()


def test_short_corrections_give_no_window_and_padding_stops_at_learner_steps():
    labels = np.zeros(50, bool)
    labels[10:20] = True  # a 10-step correction in the middle: shorter than TP
    assert valid_window_starts(labels, TO, TP, TA).size == 0
    labels[10:26] = True  # exactly TP steps: one window, no padding into learner steps
    assert valid_window_starts(labels, TO, TP, TA).tolist() == [10]
    labels = np.zeros(50, bool)
    labels[40:] = True  # the expert finishes the episode: padding past the end is allowed
    starts = valid_window_starts(labels, TO, TP, TA)
    assert starts.tolist() == list(range(40, 50 - TP + TA))


def test_batches_shapes_and_label_counts():
    sampler = WindowSampler(TO, TP, TA)
    labels = np.ones(30, bool)
    labels[5:8] = False
    obs, actions = _episode(labels)
    sampler.add_episode(obs, actions, labels)
    assert sampler.num_expert_labels == 27 and sampler.num_steps == 30
    batch = sampler.sample(5, np.random.default_rng(1))
    assert batch["obs"]["state"].shape == (5, TO, 3) and batch["action"].shape == (5, TP, 2)
    # The observation window ends where the first executed action of the chunk is.
    np.testing.assert_array_equal(
        batch["obs"]["state"][:, -1, 0], np.clip(batch["target_steps"][:, TO - 1], 0, 29)
    )
    with pytest.raises(ValueError, match="observation 'state' has"):
        sampler.add_episode({"state": np.zeros((3, 3))}, np.zeros((4, 2)), np.ones(4, bool))
    with pytest.raises(ValueError, match="no valid window"):
        WindowSampler(TO, TP, TA).sample(1, np.random.default_rng(0))
