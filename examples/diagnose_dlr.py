"""Why D(LR) does badly: its bootstrapping against HG, D(RR) and D(LR) without re-injection.

    .venv/bin/python examples/diagnose_dlr.py --preset cpu --seeds 2 --jobs 2

Four variants on the validation seeds, offline bootstrapping only, each run pinned to its own
core; then, per variant and seed, the loss at chosen epochs, D(LR)'s first re-injection, the
success rate after bootstrapping and how far training moved each Conv1d weight from its
initialisation. :mod:`drift_experiments.dlr_study` is the code and says why.
"""

import tyro

from drift_experiments.dlr_study import DlrStudySettings, dlr_study

if __name__ == "__main__":
    dlr_study(tyro.cli(DlrStudySettings, description=__doc__.split("\n\n")[0]))
