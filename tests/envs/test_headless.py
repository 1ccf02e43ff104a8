"""The offscreen GL choice made at import: EGL without a display, fork-safe llvmpipe."""

from __future__ import annotations

import sys

import pytest

from drift_envs._headless import choose_headless_gl


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the choice is Linux-only")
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
    assert choose_headless_gl(environ) == chosen
    assert environ == expected
