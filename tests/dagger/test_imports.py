"""A missing extra gives an ImportError that says what to install."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("hidden", ["tqdm", "gymnasium"])
def test_dagger_without_its_dependencies_names_the_extra(hidden):
    code = (
        f"import sys\nsys.modules[{hidden!r}] = None\n"
        "try:\n    import drift_policy.dagger\nexcept ImportError as e:\n    print(e)\n"
        "else:\n    print('imported')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    message = out.stdout.strip()
    assert hidden in message
    assert 'pip install "drift-mvs[policy]"' in message
