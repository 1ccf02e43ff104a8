"""examples/diagnose_dlr.py's weight change on real smoke runs: the initial weights it rebuilds
from the seed are the run's (two unrelated initialisations differ by about sqrt(2) of a
weight's norm; a short run moves its weights much less)."""

from __future__ import annotations

import pytest

from tests.dagger.helpers import load_example


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["HG", "D(LR), no re-injection"])
def test_weight_change_is_measured_from_the_runs_own_initial_weights(tmp_path, variant):
    diagnose = load_example("diagnose_dlr")
    args = diagnose.Args(preset="smoke", seeds=1, out=str(tmp_path))
    flags = diagnose.command(args, variant, 0)
    dagger = diagnose.dagger
    run_args = dagger.parse_args(flags)
    dagger.main(run_args)
    change = diagnose.weight_change(dagger.run_folder(run_args), flags)
    assert len(change) == 33  # every Conv1d of the smoke U-Net
    assert all(0 < c < 0.5 for c in change), change
    # Another seed's initial weights are unrelated: the same measure reads about sqrt(2).
    other = [*flags[: flags.index("--seed") + 1], "1", *flags[flags.index("--seed") + 2 :]]
    unrelated = diagnose.weight_change(dagger.run_folder(run_args), other)
    assert min(unrelated) > 1.0
