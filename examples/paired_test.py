"""Two variants compared paired: same training seed, same evaluation episodes, per group and
pooled, with the exact McNemar test on the pairs where they differ.

    .venv/bin/python examples/paired_test.py results/2026-12-20-epyc/pick_place-state-cpu \
        results/2026-12-15-to-20/microwave-state-cpu --a hg-dagger --b drift-dagger

Each group folder holds runs ``VARIANT-sSEED``; the runs' final evaluations are read from their
``metrics.jsonl``. A group may join folders with ``+`` (``NEW+OLD``: a run is taken from the
first folder that has it) and give each variant its own, ``A_FOLDERS:B_FOLDERS``: a rerun of
``--b`` in NEW, beside the ``--a`` runs it repeated there and the older ones it did not, is
``NEW+OLD:NEW``.
:func:`drift_experiments.report.paired_outcomes` is the code.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated

import tyro

from drift_experiments.report import PairedOutcomes, paired_outcomes


@dataclasses.dataclass(frozen=True)
class Args:
    """The run groups and the two variants to compare."""

    groups: Annotated[tuple[str, ...], tyro.conf.Positional]
    """run group folders (each holding VARIANT-sSEED run folders; NEW+OLD joins two,
    A_FOLDERS:B_FOLDERS gives each variant its own)"""
    a: str = "hg-dagger"
    """the first variant (its folder name without the seed)"""
    b: str = "drift-dagger"
    """the second variant"""


def main(args: Args) -> PairedOutcomes:
    print(f"| group | pairs | {args.a} | {args.b} | only {args.a} | only {args.b} | p |")
    print("|---|---|---|---|---|---|---|")
    pooled = PairedOutcomes(0, 0, 0, 0, 0)
    for group in args.groups:
        found = paired_outcomes(group, args.a, args.b)
        pooled += found
        print(f"| {group} | {found.pairs} | {found.a_successes} | {found.b_successes} | "
              f"{found.only_a} | {found.only_b} | {found.p_value:.3f} |")  # fmt: skip
    print(f"| pooled | {pooled.pairs} | {pooled.a_successes} | {pooled.b_successes} | "
          f"{pooled.only_a} | {pooled.only_b} | {pooled.p_value:.3f} |")  # fmt: skip
    return pooled


if __name__ == "__main__":
    main(tyro.cli(Args, description=__doc__.split("\n\n")[0]))
