"""The import surface: missing extras name the install command; the public names stay."""

from __future__ import annotations

import subprocess
import sys

import pytest

HINT = 'pip install "drift-mvs[policy]"'


@pytest.mark.parametrize(
    ("hidden", "module"),
    [("torch", "drift_policy"), ("torch", "drift_policy.diffusion"),
     ("diffusers", "drift_policy.diffusion")],
)  # fmt: skip
def test_missing_extra_names_the_install_command(hidden, module):
    code = (
        f"import sys; sys.modules[{hidden!r}] = None\n"
        f"try:\n    import {module}\n"
        "except ImportError as error:\n    print(error)\n    raise SystemExit(3)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 3, result.stderr
    assert HINT in result.stdout, result.stdout
    assert hidden in result.stdout


def test_the_adapter_imports_without_diffusers():
    code = "import sys; sys.modules['diffusers'] = None\nimport drift_policy\nprint('ok')"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr


# What other parts of the project (the DAgger loop, the examples) import from the top level.
PUBLIC = [
    "modulate", "set_rank", "max_rank", "demodulate", "ranks", "modulated_layers",
    "trainable_count", "inject_lora", "lora_layers", "merge_lora", "set_lora_rank",
    "LoRALayer", "RankModulated", "rebind_optimizer", "Replacement", "RankSchedule",
    "RankScheduler", "reorthonormalize", "DriftPolicyError", "DriftPolicyWarning",
    "InvalidRankError", "NoModulatedLayerError", "AlreadyModulatedError",
    "UnsupportedLayerError", "ExcludePatternError", "OptimizerStateError", "ScheduleError",
    "PolicyInputError",
]  # fmt: skip


def test_public_names():
    import drift_policy as dp
    from drift_policy.diffusion import DiffusionPolicy, PolicyConfig  # noqa: F401

    missing = [name for name in PUBLIC if not hasattr(dp, name)]
    assert missing == []
    assert set(PUBLIC) <= set(dp.__all__)
    assert dp.__version__ == "0.3.0"
    assert not hasattr(dp, "set_compute_path")  # a test and benchmark tool, not the API
    from drift_policy.modulation.modulate import max_rank, set_rank  # noqa: F401
    from drift_policy.modulation.rank_change import RankChange  # noqa: F401
    from drift_policy.optim import NOT_GIVEN, rebind_optimizer  # noqa: F401


@pytest.mark.parametrize(
    "code",
    [
        "from drift_policy import Resplit",  # now Replacement
        "from drift_policy.adapted import Resplit",
        "from drift_policy.modulation.layer import Resplit",
        "import drift_policy.modulation.spec",  # now drift_policy.adapted.spec
        "import drift_policy.modulation.split",  # now drift_policy.modulation.rank_change
        "from drift_policy.modulation.paths import SplitWeight",  # now FactoredWeight
    ],
)
def test_removed_names_are_gone(code):
    with pytest.raises(ImportError):
        exec(code, {})
