"""The paper's figures and a comparison table from DAgger run folders (matplotlib, headless).

    .venv/bin/python examples/plot_results.py runs/pick_place-state-cpu/* --out runs/plots

Groups the runs by variant (never averaging two variants), draws success against expert
labels, batch times, loss and rank (PNG), and prints and writes ``comparison.md``: one row per
variant with success, task duration, labels and training times, and their ratios to ``bc``
and ``hg-dagger`` of the same group. :mod:`drift_experiments.report` is the code.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from drift_experiments import report


@dataclasses.dataclass(frozen=True)
class Args:
    run_dirs: Annotated[tuple[str, ...], tyro.conf.Positional]
    """run folders (each with a metrics.jsonl; others are skipped)"""
    out: str = "plots"
    """folder for the PNG figures and comparison.md"""


def main(args: Args) -> list[Path]:
    groups = report.group_runs(list(args.run_dirs))
    written = report.write_plots(groups, args.out)
    table = report.comparison_table(groups)
    (Path(args.out) / "comparison.md").write_text(table + "\n")
    print(table)
    return [*written, Path(args.out) / "comparison.md"]


if __name__ == "__main__":
    for path in main(tyro.cli(Args, description=__doc__.split("\n\n")[0])):
        print(f"wrote {path}")
