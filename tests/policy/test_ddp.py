"""drift_policy.distributed with real DistributedDataParallel on two CPU processes (gloo):

- two processes with a global batch of 8 (4 each) end with the weights one process reaches
  with the batch of 8, through rank changes (set_rank down, the rank scheduler), LoRA
  injection, re-injection and merging, within a small multiple of the difference the same
  training of a plain U-Net shows (float reduction order), and equal on both processes
  (float64 and a deterministic loss: no diffusion noise);
- after every change the parameters DDP actually reduces (seen by a communication hook) are
  exactly the module's trainable ones;
- a wrapper used after a change raises StaleWrapperError; a DDP made elsewhere is rebuilt
  with the wrap_fn given, and refused (before anything changes) without one.

One spawn of two processes runs every scenario (module fixture); each test reads its part.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from policy_helpers import ACTION_DIM, COND_DIM, HORIZON, make_unet
from torch.distributed.algorithms.ddp_comm_hooks import default_hooks
from torch.nn.parallel import DistributedDataParallel

import drift_policy as dp
from drift_policy import distributed
from drift_policy.dagger.world import World
from drift_policy.ema import plain_copy
from tests.multiprocess import run_processes

BATCH = 8  # the global batch
STEPS = 6
VARIANTS = ("plain", "modulated", "scheduled", "plain-reset", "lora", "relative", "energy")
FACTOR = 10  # allowed multiple of the plain network's two-process difference
# The plain run each variant is held to: the same steps, and where LoRA gives fresh adapters
# (fresh Adam state: its first step lr * g / (|g| + eps) amplifies the float differences of
# near-zero gradients, measured 300x), a plain run whose Adam state is cleared there too.
REFERENCE = {
    "modulated": "plain",
    "scheduled": "plain",
    "lora": "plain-reset",
    "relative": "plain",
    "energy": "plain",
}
DTYPE = torch.float64  # float32 makes Adam's first steps chaotic where a gradient is near 0


def _batch(step: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(100 + step)
    sample = torch.randn(BATCH, HORIZON, ACTION_DIM, generator=g, dtype=DTYPE)
    timestep = torch.randint(0, 100, (BATCH,), generator=g)
    cond = torch.randn(BATCH, COND_DIM, generator=g, dtype=DTYPE)
    target = torch.randn(BATCH, HORIZON, ACTION_DIM, generator=g, dtype=DTYPE)
    return sample, timestep, cond, target


class Recorder:
    """The state of :func:`record`: every parameter a wrapper reduced."""

    def __init__(self) -> None:
        self.seen: list[torch.Tensor] = []


def record(state, bucket):  # no annotations: DDP checks them against its own classes
    """A DDP communication hook: note the bucket's parameters, then all-reduce as usual."""
    state.seen.extend(bucket.parameters())
    return default_hooks.allreduce_hook(None, bucket)


def _train(world: World, variant: str) -> dict:
    """STEPS Adam steps of a float32 U-Net on a deterministic MSE loss (fixed timesteps, no
    noise), this process's shard of each global batch; the changes of ``variant`` after
    steps 1, 3 (and, for LoRA, 4). Returns the effective weights and what DDP reduced."""
    unet = make_unet(dtype=DTYPE)
    if variant in ("modulated", "scheduled", "relative", "energy"):
        dp.modulate(unet)
    model: torch.nn.Module = distributed.wrap(unet) if world.distributed else unet
    opt = torch.optim.Adam(unet.parameters(), lr=1e-3)
    scheduler = None
    if variant in ("scheduled", "energy"):
        schedule = dp.RankSchedule("linear", r_max=dp.max_rank(unet), r_min=4, total_epochs=2)
        policy = dp.EnergyRanks(0.6) if variant == "energy" else "uniform"
        scheduler = dp.RankScheduler(unet, schedule, optimizer=opt, policy=policy)
        scheduler.start()
        model = distributed.rewrap(model)
    initial = {k: v.clone() for k, v in plain_copy(unet).state_dict().items()}
    reduced, stale = [], []
    recorder = None
    rows = world.shard(BATCH) if world.distributed else slice(None)
    for step in range(STEPS):
        if world.distributed and recorder is None:
            recorder = Recorder()
            model.register_comm_hook(recorder, record)
        if recorder is not None:
            recorder.seen.clear()  # what this step's backward reduces
        sample, timestep, cond, target = _batch(step)
        loss = F.mse_loss(model(sample[rows], timestep[rows], cond[rows]), target[rows])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if recorder is not None:
            trainable = distributed.trainable_parameters(unet)
            reduced.append(
                (
                    {id(p) for p in recorder.seen} == {id(p) for p in trainable},
                    len(recorder.seen),
                    len(trainable),
                    {id(p) for p in distributed.registered_parameters(model)}
                    == {id(p) for p in trainable},
                )
            )
        before = model
        if variant == "modulated" and step in (1, 3):
            model = distributed.set_rank(model, 8 if step == 1 else 4, optimizer=opt)
        elif variant in ("scheduled", "energy") and step in (1, 3):
            scheduler.step()  # type: ignore[union-attr]
            model = distributed.rewrap(model)
        elif variant == "relative" and step in (1, 3):
            ranks = dp.relative_ranks(unet, 1 / 4 if step == 1 else 1 / 8)
            model = distributed.set_rank(model, ranks, optimizer=opt)
        elif variant == "lora" and step == 1:
            model = distributed.inject_lora(model, 8, optimizer=opt)
        elif variant == "lora" and step == 3:
            generator = torch.Generator().manual_seed(5)
            model = distributed.set_lora_rank(model, 4, optimizer=opt, generator=generator)
        elif variant == "lora" and step == 4:
            model = distributed.merge_lora(model, optimizer=opt)
        elif variant == "plain-reset" and step in (1, 3, 4):
            opt.state.clear()  # fresh Adam state where LoRA's changes give fresh adapters
        if model is not before:
            recorder = None
            if world.distributed:
                try:
                    before(sample[rows], timestep[rows], cond[rows])
                    stale.append(False)
                except dp.StaleWrapperError:
                    stale.append(True)
    weights = plain_copy(unet).state_dict()
    return {
        "weights": weights,
        "moved": max(float((weights[k] - initial[k]).abs().max()) for k in weights),
        "reduced": reduced,
        "stale": stale,
        "groups": len(opt.param_groups),
        "optimizer_size": sum(len(g["params"]) for g in opt.param_groups),
        "trainable": len(distributed.trainable_parameters(unet)),
        "ranks": dp.ranks(unet) if dp.modulated_layers(unet) else None,
    }


def _foreign_wrapper(world: World) -> dict:
    """A DDP made without drift_policy.distributed: refused without wrap_fn (nothing changed),
    rebuilt with it, and tracked from then on."""
    unet = dp.modulate(make_unet(dtype=DTYPE))
    ddp = DistributedDataParallel(unet)
    opt = torch.optim.Adam(unet.parameters(), lr=1e-3)
    out = {}
    try:
        distributed.set_rank(ddp, 8, optimizer=opt)
        out["refused"] = False
    except ValueError as error:
        out["refused"] = "wrap_fn" in str(error)
    out["unchanged"] = max(r for r, _ in dp.ranks(unet).values()) == dp.max_rank(unet)
    fresh = distributed.set_rank(
        ddp, 8, optimizer=opt, wrap_fn=lambda m: DistributedDataParallel(m)
    )
    out["rebuilt"] = fresh is not ddp and isinstance(fresh, DistributedDataParallel)
    out["current"] = distributed.is_current(fresh)
    out["same_again"] = distributed.rewrap(fresh) is fresh  # nothing changed: kept
    sample, timestep, cond, target = _batch(0)
    F.mse_loss(fresh(sample[:4], timestep[:4], cond[:4]), target[:4]).backward()
    out["grads"] = all(p.grad is not None for p in distributed.trainable_parameters(unet))
    return out


def _scenarios(world: World) -> dict:
    results = {"ddp": {v: _train(world, v) for v in VARIANTS}}
    results["foreign"] = _foreign_wrapper(world)
    if world.is_main:  # one process with the whole batch, no wrapper: the reference
        results["one"] = {v: _train(World.single(), v) for v in VARIANTS}
    return results


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return run_processes(_scenarios, 2, tmp_path_factory.mktemp("ddp"))


def _difference(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def test_two_processes_match_one_through_rank_changes_and_lora(runs):
    two, one = runs[0]["ddp"], runs[0]["one"]
    for variant in VARIANTS:
        # Both processes hold the same weights, bit for bit (DDP averages identically).
        assert _difference(two[variant]["weights"], runs[1]["ddp"][variant]["weights"]) == 0
    for variant, plain in REFERENCE.items():
        reference = _difference(two[plain]["weights"], one[plain]["weights"])
        assert 0 < reference < 1e-10  # float reduction order, nothing more
        difference = _difference(two[variant]["weights"], one[variant]["weights"])
        assert difference <= FACTOR * reference, (variant, difference, reference)
        assert two[variant]["moved"] > 1e6 * difference  # it trained
        # Optimizer continuity as in one process: the same layout.
        for key in ("groups", "optimizer_size", "trainable"):
            assert two[variant][key] == one[variant][key], (variant, key)


def test_per_layer_ranks_agree_across_processes(runs):
    """The relative policy and the energy policy (whose ranks come from the weights) give
    every process, and the one-process run, the same per-layer ranks."""
    for variant in ("relative", "energy"):
        ranks = runs[0]["ddp"][variant]["ranks"]
        assert ranks == runs[1]["ddp"][variant]["ranks"] == runs[0]["one"][variant]["ranks"]
        assert len({rank for rank, _ in ranks.values()}) > 2  # per layer, not one rank
        assert all(rank < full for rank, full in ranks.values() if full > 4)


def test_ddp_reduces_exactly_the_trainable_parameters_after_each_change(runs):
    for rank in (0, 1):
        for variant in VARIANTS:
            reduced = runs[rank]["ddp"][variant]["reduced"]
            assert len(reduced) == STEPS
            for same, seen, trainable, registered in reduced:
                assert same and seen == trainable and registered, (rank, variant)
        # The trainable set really changed along the way (else the test shows nothing).
        counts = {n for _, _, n, _ in runs[rank]["ddp"]["modulated"]["reduced"]}
        assert len(counts) >= 2
        lora = [n for _, _, n, _ in runs[rank]["ddp"]["lora"]["reduced"]]
        assert len(set(lora)) >= 2


def test_a_stale_wrapper_refuses_to_run(runs):
    for rank in (0, 1):
        ddp = runs[rank]["ddp"]
        assert ddp["modulated"]["stale"] == [True, True]
        assert ddp["lora"]["stale"] == [True, True, True]
        assert ddp["scheduled"]["stale"] == [True, True]  # linear 64 -> 34 -> 4


def test_a_wrapper_made_elsewhere_needs_wrap_fn(runs):
    for rank in (0, 1):
        foreign = runs[rank]["foreign"]
        assert foreign == {
            "refused": True,
            "unchanged": True,
            "rebuilt": True,
            "current": True,
            "same_again": True,
            "grads": True,
        }


def test_plain_modules_pass_through_unwrapped():
    unet = dp.modulate(make_unet(dtype=DTYPE))
    opt = torch.optim.Adam(unet.parameters(), lr=1e-3)
    assert distributed.set_rank(unet, 8, optimizer=opt) is unet
    assert max(r for r, _ in dp.ranks(unet).values()) == 8
    assert distributed.rewrap(unet) is unet and distributed.unwrap(unet) is unet
    ids = {id(p) for g in opt.param_groups for p in g["params"]}
    assert ids == {id(p) for p in distributed.trainable_parameters(unet)}
