"""Export an episode dataset (demonstrations, or a DAgger run's online data) as a
LeRobotDataset (v3), through LeRobot's own writer.

    python examples/export_lerobot.py demos.zarr data/pick_place --repo-id local/pick_place
    python examples/export_lerobot.py runs/pick_place-state-cpu/drift-dagger-s0/online.zarr \
        data/pick_place_dagger --repo-id local/pick_place_dagger

Needs LeRobot 0.6 (Python 3.12; ``make venv-lerobot``). The features and their names are in
:mod:`drift_envs.data.lerobot`; expert-labelled frames carry ``intervention = True``, as
LeRobot's DAgger rollouts mark corrections.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated

import tyro

from drift_envs.data import EpisodeDataset
from drift_envs.data.lerobot import export_lerobot


@dataclasses.dataclass(frozen=True)
class Settings:
    source: Annotated[str, tyro.conf.Positional]
    """the episode dataset (a .zarr folder)"""
    root: Annotated[str, tyro.conf.Positional]
    """the LeRobotDataset folder to write (must not exist)"""
    repo_id: str = "local/drift_mvs"
    """the dataset's name, <user>/<name> (recorded; nothing is uploaded)"""
    videos: bool = True
    """camera images as MP4 videos (LeRobot's default), else PNG frames"""


def main(settings: Settings) -> None:
    with EpisodeDataset.open(settings.source) as source:
        out = export_lerobot(source, settings.root, settings.repo_id, use_videos=settings.videos)
        print(
            f"wrote {len(source)} episodes, {out.meta.total_frames} frames "
            f"({', '.join(out.meta.features)}) to {settings.root}"
        )


if __name__ == "__main__":
    main(tyro.cli(Settings))
