"""Resuming a run: atomic checkpoints, random-number-generator states, and the cut back of the
episode store and metrics file to what the checkpoint counted.

A checkpoint (``run_dir/checkpoint.pt``, written after every epoch and iteration) holds:

- ``config``: the run's :class:`DaggerConfig` as a dict (a resumed run must have the same);
- ``state``: the :class:`RunState` (structure of the adapted module, progress, totals, the
  cumulative training time);
- ``trainer``: the policy's, optimizer's (with its parameter order), scheduler's and EMA's
  state dicts and the random-number generators;
- ``online_episodes`` and ``metrics_lines``: how many episodes the online store and how many
  lines the metrics file held when it was written;
- ``world_size`` and ``train_generators``: how many processes trained, and each one's
  training generator (diffusion noise), in rank order; a run resumes with as many.

On resuming, the store is cut back to ``online_episodes`` (an episode appended after the
checkpoint is dropped and recorded again, identically) and the metrics file to
``metrics_lines``, so a run killed at any moment ends with the same data as an uninterrupted
one.
"""

from __future__ import annotations

import os
import pickle
import random
import secrets
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drift_policy.dagger.metrics import MetricsLog
from drift_policy.dagger.state import RunState
from drift_policy.dagger.store import EpisodeStore
from drift_policy.exceptions import CheckpointError

CHECKPOINT = "checkpoint.pt"


def save_atomically(state: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """``torch.save`` to a temporary file beside ``path``, fsync, then rename over ``path``:
    a process killed at any moment leaves the previous checkpoint or the new one, whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)


def load(path: str | os.PathLike[str], mmap: bool = False) -> dict[str, Any] | None:
    """The checkpoint at ``path``, or None if there is none (``mmap``: tensors are mapped,
    not read, for a cheap look at the counters).

    Read with ``weights_only=True``: a checkpoint holds tensors and plain containers only, so
    a run folder from elsewhere cannot execute code when it is resumed. A file holding any
    other object raises :class:`~drift_policy.exceptions.CheckpointError`."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as error:
        raise CheckpointError(
            f"{path} is not a checkpoint this package wrote: it holds objects other than "
            "tensors and plain containers, which are not loaded because unpickling them can "
            f"run code. If you trust the file, read it with torch.load(weights_only=False). "
            f"({str(error).splitlines()[0]})"
        ) from error


def read_state(run_dir: str | os.PathLike[str]) -> RunState | None:
    """The :class:`RunState` of ``run_dir``'s checkpoint, or None for a fresh folder."""
    saved = load(Path(run_dir) / CHECKPOINT, mmap=True)
    return None if saved is None else RunState.from_dict(saved["state"])


def remove_stale_temporaries(path: str | os.PathLike[str]) -> None:
    """Delete temporary files a killed :func:`save_atomically` left beside ``path``."""
    path = Path(path)
    if path.parent.is_dir():
        for stale in path.parent.glob(f".{path.name}.*.tmp"):
            stale.unlink(missing_ok=True)


def rng_state(numpy_rng: np.random.Generator, generators: dict[str, torch.Generator]) -> dict:
    """Python's, NumPy's (the given Generator), torch's global and named torch generators."""
    return {
        "python": random.getstate(),
        "numpy": numpy_rng.bit_generator.state,
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "generators": {name: g.get_state() for name, g in generators.items()},
    }


def set_rng_state(
    state: dict, numpy_rng: np.random.Generator, generators: dict[str, torch.Generator]
) -> None:
    random.setstate(state["python"])
    numpy_rng.bit_generator.state = state["numpy"]
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    for name, g in generators.items():
        g.set_state(state["generators"][name])


#: Settings added to :class:`~drift_policy.dagger.DaggerConfig` after checkpoints were first
#: written, each with the value that keeps the earlier code's behaviour: a checkpoint that does
#: not record one was written with that value.
ADDED_SETTINGS: dict[str, Any] = {
    "rank_policy": "uniform",
    "final_share": None,
    "lr_warmup_steps": 0,
}


def check_config(saved: dict[str, Any], config: dict[str, Any], run_dir: Path) -> None:
    """A checkpoint resumes only the run it was written by: the same settings (a setting it
    does not record because it is newer counts as its :data:`ADDED_SETTINGS` value)."""
    saved = {**{k: v for k, v in ADDED_SETTINGS.items() if k not in saved}, **saved}
    if saved == config:
        return
    changed = sorted(k for k in {*saved, *config} if saved.get(k) != config.get(k))
    raise ValueError(
        f"{run_dir} holds a checkpoint of a run with other settings (changed: {changed}); "
        "use another run folder, or empty this one to start over"
    )


def check_world_size(saved: dict[str, Any], world_size: int, run_dir: Path) -> None:
    """A checkpoint resumes with as many processes as it was written by (each process's
    training generator is part of the run's state)."""
    was = int(saved.get("world_size", 1))
    if was != world_size:
        raise ValueError(
            f"{run_dir} holds a checkpoint of a run trained by {was} process(es); it resumes "
            f"only with {was}, not {world_size} (same command, same --nproc_per_node and "
            "--nnodes), or empty the folder to start over"
        )


def cut_back(online: EpisodeStore, metrics: MetricsLog, saved: dict[str, Any]) -> None:
    """Cut the online store and the metrics file back to the checkpoint's counts."""
    count = saved["online_episodes"]
    if len(online) < count:
        raise ValueError(f"the online store holds {len(online)} episodes, the checkpoint {count}")
    if len(online) > count:
        online.truncate(count)
    metrics.truncate(saved["metrics_lines"])
