"""robosuite for the tests marked ``robosuite``: importable, or a skip that says how to build its
environment (under ``make test-robosuite``, which sets DRIFT_REQUIRE_ROBOSUITE, a missing
robosuite fails instead)."""

from __future__ import annotations

import os

import pytest


def require_robosuite() -> None:
    """Skip the calling test module unless robosuite and robosuite_drift import."""
    try:
        import robosuite_drift.env

        robosuite_drift.env.import_robosuite()
    except Exception:
        if os.environ.get("DRIFT_REQUIRE_ROBOSUITE"):
            raise
        pytest.skip(
            "robosuite 1.5 is not installed here: it needs MuJoCo 3.3, in its own environment "
            "(make venv-robosuite, then make test-robosuite)",
            allow_module_level=True,
        )
