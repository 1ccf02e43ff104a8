"""Which environment seeds each part of a DAgger experiment uses, in one place.

A result is only clean if the seeds that decided the design are not the seeds that are
reported, and if no evaluation episode starts where a training episode did. So the seeds fall
into four disjoint bands:

============== =============================== ============================================
part           episode ``reset(seed=...)``     used for
============== =============================== ============================================
demonstrations ``k``, k = 0, 1, ...            the expert's offline demonstrations (failed
               (below 10 000)                  attempts use up their seed)
online         ``10_000 + 1_000 * s + j``      rollout j = 1 .. 999 of training seed
                                               s = 0 .. 89
validation     ``100_000 + k``                 every choice made while developing (gate
                                               thresholds, sizes, take-over length: the old
                                               evaluation seeds, on which they were tuned)
test           ``200_000 + k``                 the evaluations that are reported
============== =============================== ============================================

:func:`check_disjoint` checks a configuration against the bands.
"""

from __future__ import annotations

from typing import Literal

Split = Literal["validation", "test"]
SPLITS: tuple[str, ...] = ("validation", "test")

DEMO_LIMIT = 10_000  # demonstration seeds are 0 .. DEMO_LIMIT - 1
ONLINE_BASE = 10_000
ONLINE_STRIDE = 1_000  # online seeds of training seed s: ONLINE_BASE + ONLINE_STRIDE * s + j
MAX_ITERATIONS = ONLINE_STRIDE - 1  # j = 1 .. 999
MAX_TRAINING_SEED = 89  # the last training seed whose online band ends below VALIDATION_BASE
VALIDATION_BASE = 100_000
TEST_BASE = 200_000
SPLIT_SIZE = 100_000  # evaluation episodes per split


def demo_seeds(attempts: int) -> range:
    """The seeds of the first ``attempts`` demonstration attempts: ``0 .. attempts - 1``."""
    return range(attempts)


def online_seed(seed: int, iteration: int) -> int:
    """The reset seed of online rollout ``iteration`` (from 1) of training seed ``seed``."""
    return ONLINE_BASE + ONLINE_STRIDE * seed + iteration


def evaluation_seeds(split: Split, episodes: int) -> range:
    """The reset seeds of ``episodes`` evaluation episodes of ``split``."""
    if split not in SPLITS:
        raise ValueError(f"evaluation split must be one of {SPLITS}, got {split!r}")
    base = VALIDATION_BASE if split == "validation" else TEST_BASE
    return range(base, base + episodes)


def check_disjoint(
    seed: int, online_iterations: int, eval_episodes: int, demo_attempts: int = 0
) -> None:
    """Raise ValueError unless the run's seeds stay inside their bands (so that demonstration,
    online, validation and test seeds never meet, for any training seed)."""
    checks = (
        ("seed", seed, 0, MAX_TRAINING_SEED),
        ("online_iterations", online_iterations, 0, MAX_ITERATIONS),
        ("eval_episodes", eval_episodes, 0, SPLIT_SIZE),
        ("demonstration attempts", demo_attempts, 0, DEMO_LIMIT),
    )
    for name, value, low, high in checks:
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise ValueError(
                f"{name} must be an int in [{low}, {high}] so that demonstration, online, "
                f"validation and test seeds stay apart (drift_policy.dagger.seeds), got {value!r}"
            )
