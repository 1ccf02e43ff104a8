"""Optional dependencies of some tests: a skip where one is not installed, a failure under
``make test`` (which sets DRIFT_REQUIRE_QLORA and installs the ``qlora`` extra)."""

from __future__ import annotations

import os

import pytest


def require_torchao() -> None:
    """Skip the calling test where torchao (the ``qlora`` extra) is missing."""
    try:
        from drift_policy.qlora import nf4

        nf4()
    except ImportError:
        if os.environ.get("DRIFT_REQUIRE_QLORA"):
            raise
        pytest.skip('torchao is not installed (pip install "drift-mvs[qlora]")')
