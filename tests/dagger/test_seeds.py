"""The seed split: demonstration, online, validation and test seeds never meet, for any
training seed and any preset of drift_experiments."""

from __future__ import annotations

import itertools

import pytest

from drift_experiments import PRESETS
from drift_policy.dagger import DaggerConfig, seeds


def _bands(seed: int, iterations: int, episodes: int, demo_attempts: int) -> dict[str, set[int]]:
    return {
        "demos": set(seeds.demo_seeds(demo_attempts)),
        "online": {seeds.online_seed(seed, j) for j in range(1, iterations + 1)},
        "validation": set(seeds.evaluation_seeds("validation", episodes)),
        "test": set(seeds.evaluation_seeds("test", episodes)),
    }


@pytest.mark.parametrize("preset", ["smoke", "demo", "cpu", "cpu-large", "paper"])
def test_the_bands_of_every_preset_and_training_seed_are_disjoint(preset):
    p = PRESETS[preset]
    attempts = p.demo_attempts()
    online_of_all_seeds: set[int] = set()
    for seed in range(seeds.MAX_TRAINING_SEED + 1):
        seeds.check_disjoint(seed, p.online_iterations, p.eval_episodes, attempts)
        bands = _bands(seed, p.online_iterations, p.eval_episodes, attempts)
        for (a, x), (b, y) in itertools.combinations(bands.items(), 2):
            assert not x & y, f"{preset}, seed {seed}: {a} and {b} share {sorted(x & y)[:3]}"
        assert not online_of_all_seeds & bands["online"]  # training seeds never share
        online_of_all_seeds |= bands["online"]
    assert min(online_of_all_seeds) == 10_001 and max(online_of_all_seeds) < 100_000


def test_the_largest_allowed_values_still_keep_apart_and_one_more_is_refused():
    top = _bands(seeds.MAX_TRAINING_SEED, seeds.MAX_ITERATIONS, seeds.SPLIT_SIZE, seeds.DEMO_LIMIT)
    for (a, x), (b, y) in itertools.combinations(top.items(), 2):
        assert not x & y, (a, b)
    limits = {
        "seed": (seeds.MAX_TRAINING_SEED + 1, 1, 1, 1),
        "online_iterations": (0, seeds.MAX_ITERATIONS + 1, 1, 1),
        "eval_episodes": (0, 1, seeds.SPLIT_SIZE + 1, 1),
        "demonstration attempts": (0, 1, 1, seeds.DEMO_LIMIT + 1),
    }
    for name, args in limits.items():
        with pytest.raises(ValueError, match=name):
            seeds.check_disjoint(*args)
    with pytest.raises(ValueError, match="seed"):
        DaggerConfig(seed=seeds.MAX_TRAINING_SEED + 1)


def test_the_seed_formulas():
    assert seeds.online_seed(0, 1) == 10_001 and seeds.online_seed(3, 7) == 13_007
    assert list(seeds.evaluation_seeds("validation", 3)) == [100_000, 100_001, 100_002]
    assert list(seeds.evaluation_seeds("test", 2)) == [200_000, 200_001]
    with pytest.raises(ValueError, match="split"):
        seeds.evaluation_seeds("train", 3)  # type: ignore[arg-type]
