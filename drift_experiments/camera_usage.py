"""What the camera arm does: how far the measured camera moves under the learner's control and
under the expert's, from the recorded episodes of a run (and its demonstrations).

Reads ``agent_pos`` (its camera position, dimensions 6-8, normalised as in
``drift_envs.spaces.AGENT_POS``) of every episode in ``RUN/online.zarr``. Step ``t`` belongs to
the learner or the expert by ``is_expert_label[t]`` (who chose the action executed at ``t``);
the camera's move from ``t`` to ``t + 1`` is counted for whoever acted at ``t``. Per controller:
camera travel per 100 steps (m), the mean distance of the camera from where it started the
episode (m), and the share of steps where it moved more than 1 mm. Demonstrations (the expert
alone) give the reference. It also sums the gate's per-episode statistics
(``fired_by_cosine``, ``fired_by_distance``, ``gate_checks``) recorded in the episodes' attrs.

Where the dataset recorded what the camera showed (``info/object_pixels`` and
``info/target_pixels``: pixels of the object and of the target in image ``t``, recorded with
pixel observations), each controller's figures also have, over every step ``t`` it acted at
(the image it acted on): ``object_in_view``, the share of steps with the object in view (at
least ``drift_envs.visibility.IN_VIEW_PIXELS`` pixels), ``object_pixels_mean``, and the same
two for the target (``target_in_view``, ``target_pixels_mean``). A dataset without them
(state observations, or recorded before they were) gives figures without these keys.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

CAMERA = slice(6, 9)  # camera_x, camera_y, camera_z in the reduced_ee / agent_pos layout
MOVED = 1e-3  # m: a step that moves the camera more than this counts as a move
#: The recorded pixel counts, and the name each one's figures carry.
VIEWS = {"info/object_pixels": "object", "info/target_pixels": "target"}


@dataclasses.dataclass(frozen=True)
class CameraUsageSettings:
    """The run (and demonstrations) to read, and where to write the figures."""

    run: Annotated[str, tyro.conf.Positional]
    """a DAgger run folder (holding online.zarr)"""
    demos: str | None = None
    """a demonstration dataset to report as well (the expert alone)"""
    json: str | None = None
    """also write the figures to this JSON file"""


def camera_positions(agent_pos: np.ndarray) -> np.ndarray:
    """The camera's world position (m) from normalised ``agent_pos`` rows."""
    from drift_envs.spaces import AGENT_POS

    low, high = AGENT_POS.low[CAMERA], AGENT_POS.high[CAMERA]
    return low + (np.asarray(agent_pos, dtype=float)[:, CAMERA] + 1.0) / 2.0 * (high - low)


@dataclasses.dataclass
class Usage:
    """Camera statistics of one controller, summed over episodes."""

    steps: int = 0
    travel_m: float = 0.0
    moving_steps: int = 0
    distance_from_start_m: float = 0.0  # summed over steps; divided in summary()
    # Per recorded count ("object", "target"): [steps, steps in view, pixels summed].
    views: dict[str, list[int]] = dataclasses.field(default_factory=dict)

    def add(self, cam: np.ndarray, mine: np.ndarray) -> None:
        """Count the moves ``cam[t] -> cam[t + 1]`` for the steps ``t`` where ``mine[t]``."""
        moves = np.linalg.norm(np.diff(cam, axis=0), axis=1)
        mask = mine[:-1]
        self.steps += int(mask.sum())
        self.travel_m += float(moves[mask].sum())
        self.moving_steps += int((moves[mask] > MOVED).sum())
        self.distance_from_start_m += float(np.linalg.norm(cam[:-1] - cam[0], axis=1)[mask].sum())

    def add_view(self, name: str, pixels: np.ndarray, mine: np.ndarray) -> None:
        """Count what image ``t`` showed of ``name`` for the steps ``t`` where ``mine[t]``."""
        from drift_envs.visibility import IN_VIEW_PIXELS

        counts = np.asarray(pixels, dtype=np.int64)[mine]
        view = self.views.setdefault(name, [0, 0, 0])
        view[0] += counts.size
        view[1] += int(np.count_nonzero(counts >= IN_VIEW_PIXELS))
        view[2] += int(counts.sum())

    def summary(self) -> dict[str, float | int]:
        n = max(self.steps, 1)
        figures: dict[str, float | int] = {
            "steps": self.steps,
            "travel_m_per_100_steps": 100.0 * self.travel_m / n,
            "mean_distance_from_start_m": self.distance_from_start_m / n,
            "moving_share": self.moving_steps / n,
        }
        for name, (steps, in_view, pixels) in self.views.items():
            if steps:  # a controller that never acted has no share to report
                figures[f"{name}_in_view"] = in_view / steps
                figures[f"{name}_pixels_mean"] = pixels / steps
        return figures


def usage(path: Path) -> dict[str, dict[str, float | int]]:
    """Camera usage of the learner and of the expert in the dataset at ``path``, and the
    gate's statistics summed over its episodes."""
    from drift_envs.data import EpisodeDataset

    learner, expert = Usage(), Usage()
    gate = {"episodes": 0, "gate_checks": 0, "fired_by_cosine": 0, "fired_by_distance": 0}
    with EpisodeDataset.open(path) as dataset:
        views = {name: what for name, what in VIEWS.items() if name in dataset.schema}
        for episode in dataset:
            cam = camera_positions(episode.observation("agent_pos"))
            labels = np.asarray(episode.read("is_expert_label"), dtype=bool)
            learner.add(cam, ~labels)
            expert.add(cam, labels)
            for name, what in views.items():
                pixels = episode.read(name)
                learner.add_view(what, pixels, ~labels)
                expert.add_view(what, pixels, labels)
            gate["episodes"] += 1
            for key in ("gate_checks", "fired_by_cosine", "fired_by_distance"):
                gate[key] += int(episode.attrs.get(key, 0))
    return {"learner": learner.summary(), "expert": expert.summary(), "gate": gate}


def _cell(figures: dict[str, float | int], key: str, digits: int) -> str:
    return f"{figures[key]:.{digits}f}" if key in figures else "-"


def camera_usage(args: CameraUsageSettings) -> dict[str, dict[str, dict[str, float | int]]]:
    report = {"online": usage(Path(args.run) / "online.zarr")}
    if args.demos is not None:
        report["demonstrations"] = usage(Path(args.demos))
    print("| data | controller | steps | travel per 100 steps (m) | mean distance from start (m)"
          " | steps moving > 1 mm |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for data, figures in report.items():
        for who in ("learner", "expert"):
            f = figures[who]
            if f["steps"]:
                travel, away = f["travel_m_per_100_steps"], f["mean_distance_from_start_m"]
                print(f"| {data} | {who} | {f['steps']} | {travel:.3f} | {away:.3f} | "
                      f"{f['moving_share']:.2f} |")  # fmt: skip
    seen = [(data, who, figures[who]) for data, figures in report.items()
            for who in ("learner", "expert") if "object_in_view" in figures[who]]  # fmt: skip
    if seen:
        print("\n| data | controller | object in view | object pixels (mean) | target in view"
              " | target pixels (mean) |")  # fmt: skip
        print("|---|---|---|---|---|---|")
        for data, who, f in seen:
            cells = [_cell(f, f"{what}_{field}", digits) for what in ("object", "target")
                     for field, digits in (("in_view", 2), ("pixels_mean", 1))]  # fmt: skip
            print(f"| {data} | {who} | {' | '.join(cells)} |")
    gate = report["online"]["gate"]
    print(f"gate: {gate['gate_checks']} checks in {gate['episodes']} online episodes; fired "
          f"by the cosine {gate['fired_by_cosine']}, by the distance "
          f"{gate['fired_by_distance']}")  # fmt: skip
    if args.json is not None:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return report
