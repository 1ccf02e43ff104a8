"""The processes of a run: one, or several launched by ``torchrun``, and what the loop asks of
them (who rolls out, which shard of a batch is whose, the reductions of the records).

    world = World.from_environment("cuda")   # torchrun's WORLD_SIZE, RANK, LOCAL_RANK
    runner = DaggerRunner(config, ..., world=world)
    ...
    world.close()

Without ``torchrun`` (or with one process) :meth:`World.from_environment` gives the single
process, and nothing is initialised. With several it initialises the default process group
(NCCL on CUDA, each process on ``cuda:LOCAL_RANK``; gloo on the CPU), the group DDP reduces
gradients over, and a second gloo group for the Python objects the loop exchanges (episodes,
evaluation outcomes, generator states, timings), so that those never go through GPU memory
and a process waiting for process 0's rollout waits on the CPU.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

# Long enough for process 0's rollout (the other processes wait for its episode): a
# pixel-observation rollout on a slow machine takes minutes, never an hour.
DEFAULT_TIMEOUT = datetime.timedelta(hours=1)


@dataclasses.dataclass
class World:
    """This process's place among ``size`` processes (``rank`` 0 is the main one)."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0
    backend: str | None = None  # None: a single process, no process group
    objects: Any = None  # the gloo group of the object collectives

    @classmethod
    def single(cls) -> World:
        return cls()

    @classmethod
    def from_environment(
        cls,
        device: str,
        environ: Mapping[str, str] | None = None,
        timeout: datetime.timedelta = DEFAULT_TIMEOUT,
    ) -> World:
        """The processes ``torchrun`` started (its ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``):
        initialises the process groups for ``device`` (``"cuda"``: NCCL, this process on
        ``cuda:LOCAL_RANK``; ``"cpu"``: gloo). One process (no ``WORLD_SIZE``, or 1): the
        single-process world, nothing initialised."""
        env = os.environ if environ is None else environ
        size = int(env.get("WORLD_SIZE", "1"))
        if size <= 1:
            return cls.single()
        rank, local_rank = int(env["RANK"]), int(env.get("LOCAL_RANK", env["RANK"]))
        kind = torch.device(device).type
        if kind not in ("cpu", "cuda"):
            raise ValueError(f"data-parallel training runs on cpu or cuda, not {device!r}")
        backend = "nccl" if kind == "cuda" else "gloo"
        if kind == "cuda":
            torch.cuda.set_device(local_rank)
        if not dist.is_initialized():
            dist.init_process_group(backend, timeout=timeout)
        objects = dist.new_group(backend="gloo", timeout=timeout) if backend != "gloo" else None
        return cls(rank, size, local_rank, backend, objects)

    def close(self) -> None:
        """Destroy the process groups (a single process has none)."""
        if self.backend is not None and dist.is_initialized():
            dist.destroy_process_group()

    # -- who does what ------------------------------------------------------------------

    @property
    def is_main(self) -> bool:
        """Process 0: it rolls out, writes the metrics, the checkpoint and the store."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    def device(self, device: str) -> torch.device:
        """This process's device for the run's ``device``: ``cuda:LOCAL_RANK`` for
        ``"cuda"`` under several processes, else ``device`` itself."""
        place = torch.device(device)
        if self.distributed and place.type == "cuda" and place.index is None:
            return torch.device("cuda", self.local_rank)
        return place

    def shard_size(self, batch_size: int) -> int:
        """Each process's part of a global batch; a batch that does not divide is refused."""
        if batch_size % self.size:
            raise ValueError(
                f"the batch size {batch_size} (the global batch, split evenly over the "
                f"processes) does not divide by the {self.size} processes: choose a batch "
                f"size that is a multiple of {self.size}, or another number of processes"
            )
        return batch_size // self.size

    def shard(self, batch_size: int) -> slice:
        """This process's rows of a global batch of ``batch_size``: a contiguous block."""
        size = self.shard_size(batch_size)
        return slice(self.rank * size, (self.rank + 1) * size)

    def generator_seed(self, seed: int) -> int:
        """The seed of this process's training generator (diffusion noise and timesteps):
        ``seed`` itself on process 0, so that one process computes what it always did, and
        an independent stream for every other process."""
        if self.rank == 0:
            return seed
        state = np.random.SeedSequence((seed, self.rank)).generate_state(1, np.uint64)
        return int(state[0])

    # -- collectives (every process calls them at the same point) ----------------------

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier(group=self.objects)

    def broadcast(self, value: Any) -> Any:
        """Process 0's ``value`` on every process (any picklable object)."""
        if not self.distributed:
            return value
        box = [value if self.is_main else None]
        dist.broadcast_object_list(box, src=0, group=self.objects)
        return box[0]

    def gather(self, value: Any) -> list[Any]:
        """Every process's ``value``, in rank order, on every process."""
        if not self.distributed:
            return [value]
        out: list[Any] = [None] * self.size
        dist.all_gather_object(out, value, group=self.objects)
        return out

    def max_and_mean(self, values: Sequence[float]) -> tuple[list[float], list[float]]:
        """The maximum and the mean over the processes of each of ``values`` (one collective);
        a single process gets its own values back."""
        if not self.distributed:
            return list(values), list(values)
        rows = np.asarray(self.gather([float(v) for v in values]), dtype=np.float64)
        return rows.max(axis=0).tolist(), rows.mean(axis=0).tolist()
