"""The expert gate: at every step of a learner's rollout, does the expert take over?

The paper's gate compares the learner's action with the action the expert proposes for the
same state and hands control to the expert when their cosine similarity falls below a
threshold. Here the cosine similarity has an epsilon in its denominator (the authors' code had
none, so a zero vector gave NaN and NaN compares false: the gate never fired), and a second
test, on the distance between the two actions, can fire on its own::

    gate = ExpertGate(cos_threshold=0.99, distance_threshold=0.1)
    decision = gate(learner_action, expert_action)   # both normalised to [-1, 1]
    decision.fire, decision.cosine, decision.distance

Why two tests. The cosine similarity only sees the angle between the two vectors: a learner
action that is the expert's scaled by any positive factor has similarity 1, and for vectors of
norm ``n`` an offset ``d`` perpendicular to them moves the similarity by only about
``d**2 / (2 n**2)``. With absolute targets (as in the MVS action spaces) both vectors point
at nearly the same place in the workspace whatever either policy wants to do next, so the
angle says little; the distance between the targets is what measures disagreement there. The
docs/dagger.md ("The gate") says why the examples use these defaults.

``reference`` (optional, e.g. the current measured pose in the action's layout) turns both
tests into tests on the two proposed *motions* ``action - reference``: the similarity then
compares directions of motion, as the paper's delta-action tasks did.

The paper's rule for the threshold (:func:`paper_cos_threshold`): the mean cosine similarity
between consecutive actions of the expert's demonstrations, in normalised action units. An
expert's own action changes by that much from one step to the next, so a learner action that
differs from the expert's by more than that is taken as disagreement.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Iterable

import numpy as np


def cosine_similarity(a: np.ndarray, b: np.ndarray, eps: float = 1e-8) -> float:
    """``a . b / max(|a| |b|, eps)``: finite for every input, 0 when either vector is zero."""
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"cosine_similarity: shapes differ, {a.shape} and {b.shape}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("cosine_similarity: inputs hold NaN or infinite values")
    return float(a @ b / max(float(np.linalg.norm(a) * np.linalg.norm(b)), eps))


@dataclasses.dataclass(frozen=True)
class GateDecision:
    """One step's verdict: ``fire`` (the expert takes over), the two measurements and which
    tests fired."""

    fire: bool
    cosine: float
    distance: float
    by_cosine: bool
    by_distance: bool


@dataclasses.dataclass(frozen=True)
class ExpertGate:
    """Fires when ``cosine < cos_threshold`` or ``distance > distance_threshold``.

    Either threshold may be ``None`` (that test is off), not both. ``distance`` is the
    Euclidean norm of the difference of the two (normalised) actions; ``eps`` is the
    similarity's denominator floor, so zero vectors give similarity 0 (and fire any
    threshold above 0) instead of NaN.
    """

    cos_threshold: float | None = 0.99
    distance_threshold: float | None = None
    eps: float = 1e-8

    def __post_init__(self) -> None:
        if self.cos_threshold is None and self.distance_threshold is None:
            raise ValueError("ExpertGate: set cos_threshold or distance_threshold (or both)")
        if self.cos_threshold is not None and not (
            isinstance(self.cos_threshold, (int, float)) and -1.0 <= self.cos_threshold <= 1.0
        ):
            raise ValueError(
                f"ExpertGate: cos_threshold must be in [-1, 1], got {self.cos_threshold!r}"
            )
        if self.distance_threshold is not None and not (
            isinstance(self.distance_threshold, (int, float))
            and self.distance_threshold >= 0
            and math.isfinite(self.distance_threshold)
        ):
            raise ValueError(
                f"ExpertGate: distance_threshold must be a finite number >= 0, got "
                f"{self.distance_threshold!r}"
            )
        if not (isinstance(self.eps, (int, float)) and self.eps > 0):
            raise ValueError(f"ExpertGate: eps must be > 0, got {self.eps!r}")

    def __call__(
        self,
        learner_action: np.ndarray,
        expert_action: np.ndarray,
        reference: np.ndarray | None = None,
    ) -> GateDecision:
        learner = np.asarray(learner_action, dtype=np.float64).ravel()
        expert = np.asarray(expert_action, dtype=np.float64).ravel()
        if learner.shape != expert.shape:
            raise ValueError(
                f"ExpertGate: learner action {learner.shape} and expert action {expert.shape} "
                "differ in shape"
            )
        if reference is not None:
            ref = np.asarray(reference, dtype=np.float64).ravel()
            if ref.shape != learner.shape:
                raise ValueError(
                    f"ExpertGate: reference {ref.shape} does not match the actions {learner.shape}"
                )
            learner, expert = learner - ref, expert - ref
        cosine = cosine_similarity(learner, expert, self.eps)
        distance = float(np.linalg.norm(learner - expert))
        by_cosine = self.cos_threshold is not None and cosine < self.cos_threshold
        by_distance = self.distance_threshold is not None and distance > self.distance_threshold
        return GateDecision(by_cosine or by_distance, cosine, distance, by_cosine, by_distance)


def paper_cos_threshold(
    episodes: Iterable[np.ndarray],
    normalise: Callable[[np.ndarray], np.ndarray] | None = None,
    eps: float = 1e-8,
) -> float:
    """The paper's gate threshold: the mean cosine similarity between consecutive actions of
    the expert's demonstrations.

    ``episodes``: one ``(T, action_dim)`` array of expert actions per demonstration.
    ``normalise`` maps one action to the gate's normalised units (e.g. the loop's
    ``ActionScale(env.action_space)``; None: the actions already are). The mean is taken over
    every consecutive pair ``(a_t, a_{t+1})`` of every episode, pooled (long episodes weigh
    more), with the same epsilon as the gate's similarity.
    """
    values: list[float] = []
    for index, actions in enumerate(episodes):
        array = np.asarray(actions, dtype=np.float64)
        if array.ndim != 2:
            raise ValueError(
                f"paper_cos_threshold: episode {index} must be (T, action_dim), got {array.shape}"
            )
        if normalise is not None:
            array = np.stack([np.asarray(normalise(a), dtype=np.float64) for a in array])
        values += [cosine_similarity(a, b, eps) for a, b in itertools.pairwise(array)]
    if not values:
        raise ValueError("paper_cos_threshold: no episode with two or more actions")
    return float(np.mean(values))
