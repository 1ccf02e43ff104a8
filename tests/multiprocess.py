"""Run a test function in several real processes (torch.distributed, gloo on the CPU), each
with its :class:`~drift_policy.dagger.World`, and collect what each returned."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from drift_policy.dagger.world import World


def _entry(rank: int, target: Callable, size: int, folder: str, args: tuple) -> None:
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    world = World.single()
    if size > 1:
        store = f"file://{Path(folder) / 'rendezvous'}"
        dist.init_process_group("gloo", init_method=store, rank=rank, world_size=size)
        world = World(rank=rank, size=size, local_rank=rank, backend="gloo")
    try:
        result = target(world, *args)
        torch.save(result, Path(folder) / f"result{rank}.pt")
    finally:
        world.close()


def run_processes(target: Callable, size: int, folder: Path, *args: Any) -> list[Any]:
    """``target(world, *args)`` in ``size`` fresh processes (spawned; ``target`` must be a
    module-level function); their return values in rank order. A failing process fails the
    call with its traceback."""
    folder.mkdir(parents=True, exist_ok=True)
    mp.start_processes(
        _entry, args=(target, size, str(folder), args), nprocs=size, start_method="spawn"
    )
    return [torch.load(folder / f"result{r}.pt", weights_only=False) for r in range(size)]
