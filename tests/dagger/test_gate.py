"""The expert gate: cosine similarity with an epsilon, threshold behaviour, the distance test."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drift_policy.dagger import ExpertGate, cosine_similarity


def test_cosine_similarity_values_and_zero_vectors():
    a = np.array([1.0, 0.0, 0.0])
    assert cosine_similarity(a, a) == pytest.approx(1.0)
    assert cosine_similarity(a, -a) == pytest.approx(-1.0)
    assert cosine_similarity(a, np.array([0.0, 2.0, 0.0])) == pytest.approx(0.0)
    assert cosine_similarity(a, 3.0 * a) == pytest.approx(1.0)  # blind to scale
    zero = np.zeros(3)
    # Without the epsilon these would be 0/0 = NaN, and NaN < threshold is False: the gate of
    # the authors' code could never fire on a zero vector.
    for x, y in ((zero, a), (a, zero), (zero, zero)):
        value = cosine_similarity(x, y)
        assert value == 0.0 and math.isfinite(value)
    tiny = np.full(3, 1e-6)
    assert cosine_similarity(tiny, tiny, eps=1e-8) == pytest.approx(3e-12 / 1e-8)
    assert cosine_similarity(tiny, tiny, eps=1e-20) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shapes differ"):
        cosine_similarity(a, np.ones(2))
    with pytest.raises(ValueError, match="NaN"):
        cosine_similarity(a, np.array([np.nan, 0.0, 0.0]))


def _at_angle(theta: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([1.0, 0.0]), np.array([math.cos(theta), math.sin(theta)])


def test_cosine_threshold_fires_strictly_below():
    gate = ExpertGate(cos_threshold=0.95)
    theta = math.acos(0.95)
    above, below = _at_angle(theta * 0.99), _at_angle(theta * 1.01)
    assert not gate(*above).fire
    decision = gate(*below)
    assert decision.fire and decision.by_cosine and not decision.by_distance
    assert decision.cosine == pytest.approx(math.cos(theta * 1.01))
    assert not gate(np.array([0.3, 0.4]), np.array([0.6, 0.8])).fire  # same direction
    # A zero vector (either side) has similarity 0: below any positive threshold, so it fires.
    assert gate(np.zeros(2), np.array([0.5, 0.5])).fire
    assert gate(np.zeros(2), np.zeros(2)).fire
    assert not ExpertGate(cos_threshold=-1.0)(np.zeros(2), np.zeros(2)).fire


def test_distance_gate_catches_what_the_cosine_cannot():
    expert = np.array([0.5, -0.2, 0.8])
    learner = 1.2 * expert  # the same direction, 19 cm further in normalised units
    only_cos = ExpertGate(cos_threshold=0.99)
    both = ExpertGate(cos_threshold=0.99, distance_threshold=0.1)
    assert not only_cos(learner, expert).fire
    decision = both(learner, expert)
    assert decision.fire and decision.by_distance and not decision.by_cosine
    assert decision.distance == pytest.approx(0.2 * np.linalg.norm(expert))
    assert not both(expert + 0.01, expert).fire
    distance_only = ExpertGate(cos_threshold=None, distance_threshold=0.05)
    assert distance_only(expert, expert + np.array([0.0, 0.06, 0.0])).fire
    assert not distance_only(np.zeros(3), np.zeros(3)).fire  # no direction test: zeros agree


def test_reference_compares_motions():
    pose = np.array([0.4, 0.4])
    learner, expert = pose + np.array([0.01, 0.0]), pose + np.array([-0.01, 0.0])
    gate = ExpertGate(cos_threshold=0.9)
    assert not gate(learner, expert).fire  # absolute targets: nearly parallel
    decision = gate(learner, expert, reference=pose)
    assert decision.fire and decision.cosine == pytest.approx(-1.0)  # opposite motions


def test_gate_arguments_are_checked():
    with pytest.raises(ValueError, match="cos_threshold or distance_threshold"):
        ExpertGate(cos_threshold=None)
    with pytest.raises(ValueError, match="cos_threshold must be in"):
        ExpertGate(cos_threshold=1.5)
    with pytest.raises(ValueError, match="distance_threshold"):
        ExpertGate(distance_threshold=-1.0)
    with pytest.raises(ValueError, match="eps"):
        ExpertGate(eps=0.0)
    with pytest.raises(ValueError, match="differ in shape"):
        ExpertGate()(np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="reference"):
        ExpertGate()(np.ones(3), np.ones(3), reference=np.ones(2))


def test_the_dagger_package_does_not_import_drift_envs():
    import subprocess
    import sys

    code = (
        "import sys, drift_policy.dagger, drift_policy\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'drift_envs')\n"
        "print(bad)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _turning(theta: float, steps: int, centre: float = 0.0) -> np.ndarray:
    """Actions that turn by ``theta`` each step around ``centre`` (consecutive cosine
    ``cos(theta)`` once ``centre`` is taken away)."""
    t = np.arange(steps)[:, None]
    return centre + np.concatenate([np.cos(theta * t), np.sin(theta * t)], axis=1)


def test_paper_cos_threshold_is_the_mean_consecutive_cosine():
    from drift_policy.dagger import ActionScale, paper_cos_threshold

    episodes = [_turning(0.1, 11), _turning(0.5, 31)]
    # Pooled over the 10 + 30 consecutive pairs.
    expected = (10 * math.cos(0.1) + 30 * math.cos(0.5)) / 40
    assert paper_cos_threshold(episodes) == pytest.approx(expected, rel=1e-12)
    # In a Box [0, 2] the same motions sit around 1: normalised to [-1, 1] first, they give
    # the same answer; without normalising, the offset makes them look nearly parallel.
    import gymnasium as gym

    space = gym.spaces.Box(0.0, 2.0, (2,))
    shifted = [_turning(0.1, 11, 1.0), _turning(0.5, 31, 1.0)]
    assert paper_cos_threshold(shifted, ActionScale(space)) == pytest.approx(expected, rel=1e-12)
    assert paper_cos_threshold(shifted) > expected + 0.05
    with pytest.raises(ValueError, match="two or more"):
        paper_cos_threshold([np.zeros((1, 2))])
    with pytest.raises(ValueError, match=r"\(T, action_dim\)"):
        paper_cos_threshold([np.zeros(5)])
