"""``--camera fixed``: the DAgger script's fixed-camera control makes its envs with
``camera="fixed"`` and keeps its runs and demonstrations apart from the active camera's."""

from __future__ import annotations

from drift_experiments.demos import demos_path, env_kwargs
from drift_experiments.settings import parse_settings


def test_the_dagger_script_runs_a_fixed_camera_in_its_own_folder_and_demonstrations():
    argv = ["--algo", "hg-dagger", "--preset", "smoke", "--task", "occluded"]
    active, fixed = parse_settings(argv), parse_settings([*argv, "--camera", "fixed"])
    assert env_kwargs(fixed) == {**env_kwargs(active), "camera": "fixed"}
    assert "camera" not in env_kwargs(active)  # an active run makes the env as before
    assert fixed.run_folder() != active.run_folder()
    assert "camera=fixed" in fixed.run_folder().name
    assert demos_path(fixed) != demos_path(active)
