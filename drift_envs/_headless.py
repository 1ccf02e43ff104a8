"""Pick an offscreen OpenGL backend before MuJoCo is imported, and say what to do when it is
too late.

MuJoCo reads ``MUJOCO_GL`` once, when it is imported. On a Linux machine without a display (a
cluster node, CI, a container) its default GLFW backend cannot open a context, so we choose
EGL there. A value the user set is never touched, and machines with a display (or macOS and
Windows, where GLFW/CGL/WGL work offscreen) are left alone.

When ``mujoco`` was imported before ``drift_envs``, it has already loaded GLFW; setting
``MUJOCO_GL`` then would not be read (and would mislead anyone who looks at it), so it is left
unset, and the first render raises :class:`drift_envs.errors.RenderingUnavailableError`
saying what to do (:func:`check_can_render`) instead of GLFW's warnings and a
``mujoco.FatalError``. State-only environments never render and work either way.

With EGL or OSMesa on a CPU, Mesa's software rasteriser (llvmpipe) renders on a pool of worker
threads, which a forked child does not inherit: a process forked after its parent rendered
(Gymnasium's async vector env uses fork on Linux) hangs at its first frame. Unless the user set
it, ``LP_NUM_THREADS=0`` makes llvmpipe render in the calling thread instead: fork-safe, and
no slower for the small frames used here (measured: 96 x 96 and 640 x 480 frames within noise).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, MutableMapping
from types import ModuleType

from drift_envs.errors import RenderingUnavailableError


def _headless_linux(environ: Mapping[str, str]) -> bool:
    return sys.platform.startswith("linux") and not (
        environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY")
    )


def choose_headless_gl(
    environ: MutableMapping[str, str] = os.environ,
    modules: Mapping[str, ModuleType] = sys.modules,
) -> str | None:
    """Set ``MUJOCO_GL=egl`` when no display is present, the user chose nothing and MuJoCo is
    not imported yet; ``LP_NUM_THREADS=0`` for the offscreen backends unless the user set it.

    Returns the backend that was set, or ``None`` when ``MUJOCO_GL`` was left as it was.
    """
    chosen = None
    if "MUJOCO_GL" not in environ and _headless_linux(environ) and "mujoco" not in modules:
        environ["MUJOCO_GL"] = chosen = "egl"
    if environ.get("MUJOCO_GL") in ("egl", "osmesa"):
        environ.setdefault("LP_NUM_THREADS", "0")  # fork-safe software rendering, see above
    return chosen


def loaded_gl_backend(mujoco: ModuleType) -> str | None:
    """The OpenGL backend the imported ``mujoco`` loaded (``"egl"``, ``"osmesa"``,
    ``"glfw"``, ``"cgl"``, ...), read from the module of ``mujoco.GLContext``; ``None`` when
    MuJoCo's rendering is disabled or unknown."""
    context = getattr(mujoco, "GLContext", None)
    module = getattr(context, "__module__", "") or ""
    prefix = "mujoco."
    return module[len(prefix) :] if module.startswith(prefix) else None


def check_can_render(mujoco: ModuleType, environ: Mapping[str, str] = os.environ) -> None:
    """Raise :class:`RenderingUnavailableError` if MuJoCo loaded GLFW on a Linux machine
    without a display, which cannot work; say why and what to do."""
    if loaded_gl_backend(mujoco) != "glfw" or not _headless_linux(environ):
        return
    setting = environ.get("MUJOCO_GL")
    why = (
        f"MUJOCO_GL is {setting!r}"
        if setting is not None
        else "mujoco was imported before drift_envs, so drift_envs could not choose EGL"
    )
    raise RenderingUnavailableError(
        "MuJoCo cannot render: this machine has no display (DISPLAY is not set) and MuJoCo "
        f"loaded its GLFW backend when it was imported ({why}). Import drift_envs before "
        "mujoco, or set MUJOCO_GL=egl (or osmesa) before Python starts, for example: "
        "MUJOCO_GL=egl python train.py. State observations (obs_type='state', no render_mode) "
        "need no rendering."
    )
