"""Pick an offscreen OpenGL backend before MuJoCo is imported.

MuJoCo reads ``MUJOCO_GL`` once, when its rendering module loads. On a Linux machine without a
display (a cluster node, CI, a container) the default GLFW backend cannot open a context, so we
choose EGL there. A value the user set is never touched, and machines with a display (or macOS
and Windows, where GLFW/CGL/WGL work offscreen) are left alone.

With EGL or OSMesa on a CPU, Mesa's software rasteriser (llvmpipe) renders on a pool of worker
threads, which a forked child does not inherit: a process forked after its parent rendered
(Gymnasium's async vector env uses fork on Linux) hangs at its first frame. Unless the user set
it, ``LP_NUM_THREADS=0`` makes llvmpipe render in the calling thread instead: fork-safe, and
no slower for the small frames used here (measured: 96 x 96 and 640 x 480 frames within noise).
"""

from __future__ import annotations

import os
import sys


def choose_headless_gl(environ: os._Environ[str] | dict[str, str] = os.environ) -> str | None:
    """Set ``MUJOCO_GL=egl`` when no display is present and the user chose nothing, and
    ``LP_NUM_THREADS=0`` for the offscreen backends unless the user set it.

    Returns the backend that was set, or ``None`` when ``MUJOCO_GL`` was left as it was.
    """
    chosen = None
    if (
        "MUJOCO_GL" not in environ
        and sys.platform.startswith("linux")
        and not (environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))
    ):
        environ["MUJOCO_GL"] = chosen = "egl"
    if environ.get("MUJOCO_GL") in ("egl", "osmesa"):
        environ.setdefault("LP_NUM_THREADS", "0")  # fork-safe software rendering, see above
    return chosen
