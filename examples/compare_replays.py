"""Replays of one source against a reference replay: loss, prequential-loss and CT ratios
(geometric means over their iterations) and their final evaluations paired by evaluation
seed, with the exact McNemar test.

    .venv/bin/python examples/compare_replays.py runs/replay/hg runs/replay/drift runs/replay/lora

:func:`drift_experiments.replay.comparison_table` is the code.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from drift_experiments.replay import comparison_table


@dataclasses.dataclass(frozen=True)
class Args:
    """The reference replay and the replays to compare with it."""

    reference: Annotated[Path, tyro.conf.Positional]
    """the reference replay's folder (its summary.json and replay.jsonl)"""
    folders: Annotated[tuple[Path, ...], tyro.conf.Positional]
    """replays of the same source"""
    late_from: int = 10
    """the late prequential ratio leaves out this many first iterations"""


if __name__ == "__main__":
    args = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    print(comparison_table(args.reference, list(args.folders), args.late_from), end="")
