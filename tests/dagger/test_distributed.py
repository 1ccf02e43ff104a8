"""The DAgger loop on several processes (gloo on the CPU):

- the trainer on two processes (global batch 8, shards of 4) ends with the weights one
  process reaches with the batch of 8, through the scheduled rank changes and the switch to
  online, within a small multiple of the same difference for full-rank training; its unit
  figures are the slowest process's (MAX) and the same on every process;
- evaluation episodes split across two processes give exactly what one process computes on
  the same seeds;
- a batch that does not divide by the processes is refused before anything runs;
- examples/dagger.py's smoke preset under ``torchrun --nproc_per_node=2`` (drift-dagger and
  drift-dagger-lora-sched) writes the metrics keys of a one-process run, a success rate and
  ``world_size``; killed (the whole job, SIGKILL) and started again, it resumes and ends with
  the episodes, losses and weights of an uninterrupted two-process run.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import drift_envs
from drift_policy.dagger import DaggerConfig, World, evaluate_waves, read_metrics
from drift_policy.dagger.training import Trainer
from drift_policy.ema import plain_copy
from tests.dagger.helpers import DeterministicPolicy, kill_during_online, window_sampler
from tests.envs.helpers import EXAMPLES
from tests.multiprocess import run_processes

FACTOR = 10
BATCH = 8


def _train(world: World, algo: str) -> dict:
    """Two offline epochs (the linear schedule 32 -> 18 -> 4 for drift-dagger, then the
    switch) and one online pass, as the runner drives the trainer."""
    config = DaggerConfig(
        algo=algo, offline_epochs=2, online_iterations=1, batch_size=BATCH, lr=1e-3,
        r_min=4, decay="linear", eval_episodes=1, seed=0,
    )  # fmt: skip
    policy = DeterministicPolicy()
    trainer = Trainer(config, policy, "noise_net", torch.device("cpu"), world)
    trainer.start(trainer.plan.start())
    sampler, units, local, ranks = window_sampler(), [], [], []
    for epoch in (1, 2, "online"):
        unit = trainer.train(sampler, 1.0)
        if epoch != "online":
            unit = unit.plus_change(trainer.end_epoch().seconds)
        if epoch == 2:
            unit = unit.plus_change(trainer.to_online().seconds)
        local.append(unit)
        units.append(unit.over(world))
        ranks.append(trainer.rank())
    return {
        "weights": plain_copy(policy).state_dict(),
        "units": units,
        "local": local,
        "ranks": ranks,
    }


# QR re-orthonormalises (and rebuilds the DDP wrapper) after every step; MPLO replaces its
# layers at the switch.
TRAINED = ("hg-dagger", "drift-dagger", "drift-dagger-qr", "drift-dagger-mplo")


def _trainer_runs(world: World) -> dict:
    out = {algo: _train(world, algo) for algo in TRAINED}
    if world.is_main:
        out["one"] = {algo: _train(World.single(), algo) for algo in TRAINED}
    return out


def _difference(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k] - b[k]).abs().max()) for k in a)


@pytest.fixture(scope="module")
def trainer_runs(tmp_path_factory):
    return run_processes(_trainer_runs, 2, tmp_path_factory.mktemp("trainer"))


def test_two_trainer_processes_match_one_through_the_schedule(trainer_runs):
    two, one = trainer_runs[0], trainer_runs[0]["one"]
    assert two["drift-dagger"]["ranks"] == [18, 4, 4]  # linear 32 -> 18 -> 4: two changes
    reference = _difference(two["hg-dagger"]["weights"], one["hg-dagger"]["weights"])
    assert 0 < reference < 1e-10
    for algo in TRAINED:
        assert _difference(two[algo]["weights"], trainer_runs[1][algo]["weights"]) == 0
        assert two[algo]["ranks"] == one[algo]["ranks"]
        assert [u.batches for u in two[algo]["units"]] == [u.batches for u in one[algo]["units"]]
    for algo in TRAINED[1:]:
        difference = _difference(two[algo]["weights"], one[algo]["weights"])
        assert difference <= FACTOR * reference, (algo, difference, reference)
    # The loss of the records is the global batch's: the mean over the two shards.
    for a, b in zip(two["drift-dagger"]["units"], one["drift-dagger"]["units"], strict=True):
        assert a.loss == pytest.approx(b.loss, rel=1e-9)


def test_unit_figures_are_the_slowest_process_and_agree(trainer_runs):
    for algo in ("hg-dagger", "drift-dagger"):
        zero, one = trainer_runs[0][algo], trainer_runs[1][algo]
        assert zero["units"] == one["units"]
        for i, unit in enumerate(zero["units"]):
            for key in ("batch_time_sum_s", "change_s"):
                slowest = max(getattr(zero["local"][i], key), getattr(one["local"][i], key))
                assert getattr(unit, key) == slowest
            record = unit.record()
            assert record["train_time_s"] == unit.batch_time_sum_s
            assert record["mbt_s"] == unit.batch_time_sum_s / unit.batches
            assert unit.ct_s == unit.batch_time_sum_s + unit.change_s
        # The rank changes are timed: two scheduled changes (the second with the switch).
        if algo == "drift-dagger":
            assert all(u.change_s > 0 for u in zero["units"][:2])
        assert zero["units"][-1].change_s == 0  # an online pass changes nothing


def test_a_batch_that_does_not_divide_is_refused():
    config = DaggerConfig(batch_size=16, offline_epochs=1, eval_episodes=1)
    with pytest.raises(ValueError, match=r"batch size 16 .* does not divide by the 3 processes"):
        Trainer(config, DeterministicPolicy(), "noise_net", torch.device("cpu"), World(0, 3))
    assert World(1, 4).shard(16) == slice(4, 8)


# -- evaluation split across processes ------------------------------------------------------

CAP = 200  # steps: the expert needs 135 to 165 on these seeds
NAMES = {"agent_pos": "agent_pos", "environment_state": "environment_state"}
EVAL_SEEDS = [200_000, 200_001, 200_002, 200_003, 200_004]


class WithExpert(gym.Wrapper):
    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.expert = drift_envs.make_expert(env)

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.expert.reset()
        return out


def _envs(width: int) -> gym.vector.SyncVectorEnv:
    def make() -> gym.Env:
        env = gym.make("DriftMVS-PickPlace-v0", obs_type="state", max_episode_steps=CAP)
        return WithExpert(env)

    return gym.vector.SyncVectorEnv([make for _ in range(width)])


def _noisy_expert(envs: gym.vector.SyncVectorEnv, seed: int):
    """The experts' actions plus noise on the gripper's target position from a generator
    seeded by ``seed``: the episodes' durations depend on the noise (a learner whose sampling
    is random)."""
    generator = torch.Generator().manual_seed(seed)

    def act(obs: dict) -> np.ndarray:
        actions = np.stack([env.expert.act() for env in envs.envs])[:, None]
        noise = torch.randn(actions.shape, generator=generator, dtype=torch.float64).numpy()
        noise[..., 3:] = 0  # TCP x, y, z only (more noise, or on every dimension, fails all)
        return actions + 0.003 * noise

    return act


def _evaluations(world: World) -> dict:
    envs = _envs(2)
    out = {}
    for offset in (0, 1):

        def actor_for(seed: int, offset: int = offset):
            return _noisy_expert(envs, seed + offset)

        result = evaluate_waves(envs, actor_for, EVAL_SEEDS, NAMES, 2, 2, world)
        out[offset] = (result.seeds, result.successes, result.durations)
    envs.close()
    return out


def test_evaluation_split_across_processes_equals_one_process(tmp_path):
    two = run_processes(_evaluations, 2, tmp_path / "two")
    one = _evaluations(World.single())
    assert two[0] == two[1] == one  # every process gets the gathered outcomes
    seeds, _, durations = one[0]
    assert seeds == tuple(EVAL_SEEDS)
    # The noise decides the outcomes, so a wrong seeding or order would show.
    assert one[1][2] != durations and len(set(durations)) > 1 and any(one[0][1])


# -- examples/dagger.py under torchrun --------------------------------------------------------


def _command(out: Path, run_dir: Path, algo: str, processes: int | None = 2) -> list[str]:
    launch = [sys.executable]
    if processes is not None:
        launch += ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}"]
    return [
        *launch,
        str(EXAMPLES / "dagger.py"),
        f"--algo={algo}",
        "--preset=smoke",
        f"--out={out}",
        f"--run-dir={run_dir}",
        "--threads=1",
        "--online-iterations=5",
        "--videos=0",
        "--no-plots",
        "--no-progress",
    ]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(EXAMPLES.parent), "OMP_NUM_THREADS": "1"}


def test_torchrun_refuses_a_batch_that_does_not_divide(tmp_path):
    run_dir = tmp_path / "run"
    done = subprocess.run(
        _command(tmp_path, run_dir, "drift-dagger", processes=3),
        env=_env(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode != 0
    assert "batch size 16" in done.stderr and "the 3 processes" in done.stderr
    assert not (run_dir / "metrics.jsonl").exists() and not (tmp_path / "demos").exists()


def _kill_job(pid: int) -> None:
    """SIGKILL torchrun's agent and every process under it: its workers run in sessions of
    their own, so killing the agent (or its process group) alone would leave them running."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(parent, []).append(int(stat.parent.name))
    job, todo = [], [pid]
    while todo:
        job.append(todo.pop())
        todo += children.get(job[-1], [])
    for member in job:
        with contextlib.suppress(ProcessLookupError):  # ended already
            os.kill(member, signal.SIGKILL)


def _weights(run_dir: Path) -> dict:
    return torch.load(run_dir / "checkpoint.pt", weights_only=True)["trainer"]["policy"]


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["drift-dagger", "drift-dagger-lora-sched"])
def test_torchrun_smoke_run_killed_resumes_to_the_uninterrupted_run(tmp_path, algo):
    out, env = tmp_path, _env()
    single = tmp_path / "single"
    subprocess.run(_command(out, single, algo, None), check=True, env=env, capture_output=True)
    whole = tmp_path / "whole"
    subprocess.run(_command(out, whole, algo), check=True, env=env, capture_output=True)

    # The same records as one process, a success rate, and the number of processes.
    one = list(read_metrics(single / "metrics.jsonl"))
    two = list(read_metrics(whole / "metrics.jsonl"))
    assert [list(r) for r in two] == [list(r) for r in one]
    summary = json.loads((whole / "summary.json").read_text())
    assert (
        summary["world_size"] == 2
        and json.loads((single / "summary.json").read_text())["world_size"] == 1
    )
    assert 0 <= summary["final_success_rate"] <= 1
    assert summary["sessions"][0]["world_size"] == 2
    # The cumulative training time grows by each unit's training time at least (plus its
    # rank changes), as the records of every process agreed.
    ct = [0.0] + [r["ct_s"] for r in two]
    for before, after, record in zip(ct[:-1], ct[1:], two, strict=True):
        assert after - before >= record["train_time_s"] - 1e-9, record
    assert summary["ct_s"] == ct[-1] > summary["ct_offline_s"] + summary["ct_online_s"]

    killed = tmp_path / "killed"
    # the whole job killed during the online phase, twice
    kills = kill_during_online(
        _command(out, killed, algo), env, killed, deadline_s=300, kill=_kill_job
    )
    assert kills >= 1
    done = subprocess.run(
        _command(out, killed, algo), env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"resuming {killed}: after online iteration" in done.stdout

    ra = two
    rb = list(read_metrics(killed / "metrics.jsonl"))
    assert [(r["stage"], r.get("epoch"), r.get("iteration")) for r in rb] == [
        (r["stage"], r.get("epoch"), r.get("iteration")) for r in ra
    ]
    for key in ("loss", "labels_online", "rank", "eval_success_rate", "eval_durations"):
        assert [r.get(key) for r in rb] == [r.get(key) for r in ra], key
    wa, wb = _weights(whole), _weights(killed)
    assert wa.keys() == wb.keys()
    for name, tensor in wa.items():
        torch.testing.assert_close(wb[name], tensor, rtol=0, atol=0, msg=name)


def test_a_checkpoint_resumes_with_its_number_of_processes(tmp_path):
    from drift_policy.dagger import resume

    resume.check_world_size({"world_size": 2}, 2, tmp_path)
    resume.check_world_size({}, 1, tmp_path)  # a checkpoint from before: one process
    with pytest.raises(
        ValueError, match=r"trained by 2 process\(es\); it resumes only with 2, not 4"
    ):
        resume.check_world_size({"world_size": 2}, 4, tmp_path)
    # Without torchrun's variables (or with one process): the single process, no group.
    assert World.from_environment("cpu", environ={}) == World.single()
    assert World.from_environment("cpu", environ={"WORLD_SIZE": "1", "RANK": "0"}).size == 1
    assert World(1, 2, 1, "nccl").device("cuda") == torch.device("cuda", 1)
    assert World.single().device("cuda:3") == torch.device("cuda", 3)
