"""Pick an offscreen OpenGL backend before MuJoCo is imported.

MuJoCo reads ``MUJOCO_GL`` once, when its rendering module loads. On a Linux machine without a
display (a cluster node, CI, a container) the default GLFW backend cannot open a context, so we
choose EGL there. A value the user set is never touched, and machines with a display (or macOS
and Windows, where GLFW/CGL/WGL work offscreen) are left alone.
"""

from __future__ import annotations

import os
import sys


def choose_headless_gl(environ: os._Environ[str] | dict[str, str] = os.environ) -> str | None:
    """Set ``MUJOCO_GL=egl`` when no display is present and the user chose nothing.

    Returns the backend that was set, or ``None`` when nothing was changed.
    """
    if "MUJOCO_GL" in environ:
        return None
    if not sys.platform.startswith("linux"):
        return None
    if environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"):
        return None
    environ["MUJOCO_GL"] = "egl"
    return "egl"
