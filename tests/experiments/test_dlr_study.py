"""The D(LR) study's weight change on real smoke runs: the initial weights it rebuilds
from the seed are the run's (two unrelated initialisations differ by about sqrt(2) of a
weight's norm; a short run moves its weights much less)."""

from __future__ import annotations

import pytest

from drift_experiments import dlr_study, run
from drift_experiments.settings import parse_settings


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["HG", "D(LR), no re-injection"])
def test_weight_change_is_measured_from_the_runs_own_initial_weights(tmp_path, variant):
    args = dlr_study.DlrStudySettings(preset="smoke", seeds=1, out=str(tmp_path))
    flags = dlr_study.command(args, variant, 0)
    settings = parse_settings(flags)
    run(settings)
    change = dlr_study.weight_change(settings.run_folder(), flags)
    assert len(change) == 33  # every Conv1d of the smoke U-Net
    assert all(0 < c < 0.5 for c in change), change
    # Another seed's initial weights are unrelated: the same measure reads about sqrt(2).
    other = [*flags[: flags.index("--seed") + 1], "1", *flags[flags.index("--seed") + 2 :]]
    unrelated = dlr_study.weight_change(settings.run_folder(), other)
    assert min(unrelated) > 1.0
