"""Test set-up for drift_policy."""

from __future__ import annotations

import os

import torch

# Under pytest-xdist every worker would start one OpenMP thread per core; on 2 shared cores
# that oversubscription made the suite 15x slower. One thread per worker.
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
