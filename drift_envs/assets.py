"""Where the MJCF files are at run time.

A wheel carries them inside the package (``drift_envs/_assets/xarm7_dual``, see the
force-include in pyproject.toml); an editable install reads them from the repository's
``assets/xarm7_dual``. Nothing is ever downloaded.
"""

from __future__ import annotations

from pathlib import Path

from drift_envs.errors import AssetNotFoundError

_ROBOT_FOLDER = "xarm7_dual"


def asset_dir() -> Path:
    """The folder holding xarm7.xml, the tools, the rails and the scenes."""
    package = Path(__file__).resolve().parent
    candidates = (
        package / "_assets" / _ROBOT_FOLDER,  # installed wheel
        package.parent / "assets" / _ROBOT_FOLDER,  # editable install / source tree
    )
    for folder in candidates:
        if (folder / "xarm7.xml").is_file():
            return folder
    searched = ", ".join(str(c) for c in candidates)
    raise AssetNotFoundError(f"MJCF assets not found; searched {searched}")


def asset_path(name: str) -> Path:
    """Path of one asset file, for example ``asset_path("xarm7.xml")``."""
    path = asset_dir() / name
    if not path.is_file():
        raise AssetNotFoundError(f"asset file {name!r} not found in {path.parent}")
    return path
