"""Regenerate one of the paper's tables: run (or resume) its sweep, then write the table.

    .venv/bin/python examples/reproduce.py decay --preset cpu --seeds 3 --jobs 2
    .venv/bin/python examples/reproduce.py benchmark --preset cpu --seeds 3 --jobs 2
    .venv/bin/python examples/reproduce.py mbt --preset cpu-large --seeds 3 --jobs 2
    .venv/bin/python examples/reproduce.py rmin --preset cpu --report-only
    .venv/bin/python examples/reproduce.py appendix --preset cpu --seeds 3 --jobs 2
    .venv/bin/python examples/reproduce.py rank-policies --preset cpu-large --seeds 3 --jobs 2

Tables: decay, rmin, benchmark, mbt, microwave-rmin and appendix (the appendix's QR, FPMO,
MPLO, DSR and QLoRA beside D; QLoRA needs the qlora extra), and rank-policies, which is not
the paper's (D(RR) with the uniform, relative and energy rank policies beside HG). Every row
times every seed is one DAgger run, pinned to its own core with one torch thread, ``--jobs``
at a time, the rows of one seed side by side; running the same command again resumes. Each
run's launch (core, load, wall time, command, git commit, package versions, processor) is
recorded in its folder. The table goes to ``OUT/tables/TABLE-PRESET.md``, our figures beside
the paper's.
:mod:`drift_experiments.sweep` is the code.
"""

import tyro

from drift_experiments.sweep import SweepSettings, reproduce

if __name__ == "__main__":
    reproduce(tyro.cli(SweepSettings, description=__doc__.split("\n\n")[0]))
