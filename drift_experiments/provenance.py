"""Where a result came from: the code's git commit (and whether the tree had changes), the
versions of the packages that compute it, and the machine's processor."""

from __future__ import annotations

import functools
import importlib.metadata
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

PACKAGES = ("drift-mvs", "torch", "mujoco", "numpy", "gymnasium", "mink", "diffusers")
REPOSITORY = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(REPOSITORY), *args], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def git_state() -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the checkout this package runs
    from (None where it is not a git checkout, e.g. an installed wheel)."""
    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def package_versions() -> dict[str, str | None]:
    versions: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


@functools.cache
def _cpuinfo() -> dict[str, str]:
    """The first processor's fields in ``/proc/cpuinfo`` (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    fields: dict[str, str] = {}
    for line in text.split("\n\n", 1)[0].splitlines():
        key, _, value = line.partition(":")
        fields[key.strip()] = value.strip()
    return fields


def cpu_model() -> str:
    """The processor's model name (``/proc/cpuinfo`` on Linux, else the platform's word)."""
    return _cpuinfo().get("model name") or platform.processor() or platform.machine()


def cpu_identity() -> dict[str, Any]:
    """The processor's family and model numbers and its widest vector extension
    (``/proc/cpuinfo`` on x86 Linux; None where not known). Two machines may report the same
    model name and differ in both: in speed, and, through the kernels a library picks for
    the extension, in the last bits of floating-point results."""
    identity: dict[str, Any] = {"family": None, "model": None, "vector": None}
    fields = _cpuinfo()
    for key, name in (("cpu family", "family"), ("model", "model")):
        if fields.get(key, "").isdigit():
            identity[name] = int(fields[key])
    if "flags" in fields:
        flags = set(fields["flags"].split())
        widest = [v for v in ("avx512f", "avx2", "avx", "sse4_2") if v in flags]
        identity["vector"] = widest[0] if widest else "none"
    return identity


def provenance() -> dict[str, Any]:
    """All of it, as one JSON-ready record."""
    return {
        **git_state(),
        "versions": package_versions(),
        "python": platform.python_version(),
        "cpu": cpu_model(),
        "cpu_id": cpu_identity(),
        "cpu_count": os.cpu_count(),
        "platform": sys.platform,
    }


def relative_to_repository(path: str | Path) -> str:
    """An absolute ``path`` inside the repository made relative to it (so records name no
    machine's absolute paths); anything else as given."""
    if not Path(path).is_absolute():
        return str(path)
    try:
        return str(Path(path).resolve().relative_to(REPOSITORY))
    except ValueError:
        return str(path)
