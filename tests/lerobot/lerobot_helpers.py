"""LeRobot for the tests marked ``lerobot``: importable, or a skip that says what to install
(under ``make test``, which sets DRIFT_REQUIRE_LEROBOT, a missing LeRobot fails instead)."""

from __future__ import annotations

import os

import pytest


def require_lerobot() -> None:
    """Skip the calling test module unless LeRobot 0.6 imports."""
    try:
        import lerobot  # noqa: F401
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: F401
    except Exception:
        if os.environ.get("DRIFT_REQUIRE_LEROBOT"):
            raise
        pytest.skip(
            "LeRobot 0.6 is not installed: it needs Python 3.12 (make venv-lerobot, then "
            "make test-lerobot)",
            allow_module_level=True,
        )


def state_policy(down_dims=(64, 128, 256), horizon=16, seed=0):
    """LeRobot's DiffusionPolicy on our state observations, without any download (built as
    benchmarks/lerobot_step.py builds it)."""
    return load_benchmark().make_policy(tuple(down_dims), horizon, seed)


def load_benchmark():
    """``benchmarks/lerobot_step.py`` as a module (its folder on the path, for bench_timing)."""
    import importlib.util
    import sys
    from pathlib import Path

    folder = Path(__file__).resolve().parents[2] / "benchmarks"
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))
    spec = importlib.util.spec_from_file_location("lerobot_step", folder / "lerobot_step.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def random_batch(policy, batch=4, seed=0):
    """A training batch of the shapes ``policy.forward`` takes (already normalised)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    cfg = policy.config
    obs = cfg.n_obs_steps
    return {
        "observation.state": torch.randn(batch, obs, 10, generator=g),
        "observation.environment_state": torch.randn(batch, obs, 16, generator=g),
        "action": torch.randn(batch, cfg.horizon, 10, generator=g),
        "action_is_pad": torch.zeros(batch, cfg.horizon, dtype=torch.bool),
    }


def unet_output(policy, seed=0):
    """The U-Net's output at fixed inputs: the function DRIFT modulates."""
    import torch

    g = torch.Generator().manual_seed(seed)
    cfg = policy.config
    x = torch.randn(3, cfg.horizon, 10, generator=g)
    t = torch.tensor([0, 17, 63])
    cond = torch.randn(3, (10 + 16) * cfg.n_obs_steps, generator=g)
    with torch.no_grad():
        return policy.diffusion.unet(x, t, global_cond=cond)


def rel_err(a, b) -> float:
    return float((a - b).norm() / b.norm())


def load_example(name: str):
    """``examples/<name>.py`` as a module (registered, so its dataclasses resolve)."""
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
