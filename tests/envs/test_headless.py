"""The offscreen GL choice made at import: EGL without a display, fork-safe llvmpipe, and a
clear error when mujoco was imported first on a machine without a display."""

from __future__ import annotations

import os
import subprocess
import sys
import types

import pytest

from drift_envs._headless import check_can_render, choose_headless_gl, loaded_gl_backend
from drift_envs.errors import RenderingUnavailableError

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux-only choice")


@linux_only
@pytest.mark.parametrize(
    ("environ", "chosen", "expected"),
    [
        ({}, "egl", {"MUJOCO_GL": "egl", "LP_NUM_THREADS": "0"}),
        ({"LP_NUM_THREADS": "4"}, "egl", {"MUJOCO_GL": "egl", "LP_NUM_THREADS": "4"}),
        ({"MUJOCO_GL": "osmesa"}, None, {"MUJOCO_GL": "osmesa", "LP_NUM_THREADS": "0"}),
        ({"MUJOCO_GL": "glfw"}, None, {"MUJOCO_GL": "glfw"}),
        ({"DISPLAY": ":0"}, None, {"DISPLAY": ":0"}),
    ],
)
def test_choice_of_backend_and_render_threads(environ, chosen, expected):
    assert choose_headless_gl(environ, modules={}) == chosen
    assert environ == expected


@linux_only
def test_mujoco_imported_first_leaves_mujoco_gl_unset():
    """Too late to choose: MUJOCO_GL is not set (it would not be read, and would mislead)."""
    environ: dict[str, str] = {}
    assert choose_headless_gl(environ, modules={"mujoco": types.ModuleType("mujoco")}) is None
    assert environ == {}


def _fake_mujoco(backend: str) -> types.ModuleType:
    module = types.ModuleType("mujoco")
    module.GLContext = type("GLContext", (), {"__module__": f"mujoco.{backend}"})
    return module


@linux_only
def test_glfw_without_a_display_is_reported_with_what_to_do():
    assert loaded_gl_backend(_fake_mujoco("egl")) == "egl"
    check_can_render(_fake_mujoco("egl"), {})  # headless EGL: fine
    check_can_render(_fake_mujoco("glfw"), {"DISPLAY": ":0"})  # GLFW with a display: fine
    with pytest.raises(RenderingUnavailableError, match="MUJOCO_GL is 'glfw'"):
        check_can_render(_fake_mujoco("glfw"), {"MUJOCO_GL": "glfw"})
    with pytest.raises(RenderingUnavailableError, match="imported before drift_envs"):
        check_can_render(_fake_mujoco("glfw"), {})


@linux_only
def test_importing_mujoco_first_on_a_headless_machine_gives_a_clear_error():
    """The real thing, in a fresh interpreter without a display: state observations work,
    the first render raises our error (not GLFW's warnings and a mujoco.FatalError)."""
    code = (
        "import mujoco\n"
        "import os, gymnasium as gym, drift_envs\n"
        "print('SET', 'MUJOCO_GL' in os.environ)\n"
        "env = gym.make('DriftMVS-PickPlace-v0', obs_type='state')\n"
        "env.reset(seed=0)\n"
        "env.step(env.action_space.sample())\n"
        "print('STATE OK')\n"
        "try:\n"
        "    gym.make('DriftMVS-PickPlace-v0').reset(seed=0)\n"
        "except drift_envs.errors.RenderingUnavailableError as exc:\n"
        "    print('ERROR', exc)\n"
    )
    environ = {
        k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")
    }
    result = subprocess.run(
        [sys.executable, "-c", code], env=environ, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    lines = dict(line.split(" ", 1) for line in result.stdout.strip().splitlines())
    assert lines["SET"] == "False"
    assert lines["STATE"] == "OK"
    assert "Import drift_envs before mujoco" in lines["ERROR"]
    assert "MUJOCO_GL=egl" in lines["ERROR"]
    assert "GLFWError" not in result.stderr and "FatalError" not in result.stderr
