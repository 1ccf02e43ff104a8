"""Replays of one source against a reference replay: loss, prequential-loss and CT ratios
(geometric means over their iterations) and their final evaluations paired by evaluation
seed, with the exact McNemar test; or, with ``--pool``, the replays of several sources
pooled by name against each source's reference replay.

    .venv/bin/python examples/compare_replays.py runs/replay/hg runs/replay/drift runs/replay/lora
    .venv/bin/python examples/compare_replays.py --pool runs/replay/s0 runs/replay/s1 runs/replay/s2

:func:`drift_experiments.replay.comparison_table` and
:func:`drift_experiments.replay.pooled_table` are the code.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from drift_experiments.replay import comparison_table, pooled_table


@dataclasses.dataclass(frozen=True)
class Args:
    """The reference replay and the replays to compare with it."""

    reference: Annotated[Path, tyro.conf.Positional]
    """the reference replay's folder (its summary.json and replay.jsonl); with --pool, the
    first source folder"""
    folders: Annotated[tuple[Path, ...], tyro.conf.Positional]
    """replays of the same source; with --pool, the other source folders"""
    late_from: int = 10
    """the late prequential ratio leaves out this many first iterations"""
    pool: bool = False
    """pool several sources: each folder holds one source's replays, one subfolder each"""
    reference_name: str = "hg"
    """with --pool: the name of the reference replay in every source folder"""


if __name__ == "__main__":
    args = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    if args.pool:
        sources = [args.reference, *args.folders]
        print(pooled_table(sources, args.reference_name, args.late_from), end="")
    else:
        print(comparison_table(args.reference, list(args.folders), args.late_from), end="")
