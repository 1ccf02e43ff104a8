"""Replaying a run's online episodes to another learner (drift_experiments.replay): the replay
trains exactly as the loop trains after a rollout, so replaying a run to its own learner gives
back the run's online losses bit for bit; another learner is scored on the same episodes."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from drift_experiments import PRESETS, Output, Settings, run
from drift_experiments.replay import replay
from drift_policy.dagger import read_metrics

pytestmark = pytest.mark.slow


def smoke(out: Path, run_dir: Path | None, algo: str) -> Settings:
    return Settings(
        algo=algo,
        preset="smoke",
        eval_split="validation",
        config=dataclasses.replace(PRESETS["smoke"], online_iterations=3),
        output=Output(out=str(out), run_dir=None if run_dir is None else str(run_dir),
                      videos=0, plots=False, progress=False, threads=1),
    )  # fmt: skip


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> tuple[Path, Path]:
    """A finished hg-dagger smoke run with three online episodes, and its OUT folder."""
    out = tmp_path_factory.mktemp("replay")
    run(smoke(out, out / "hg-source", "hg-dagger"))
    return out, out / "hg-source"


def test_replaying_a_run_to_its_own_learner_gives_back_its_online_losses(source):
    out, run_dir = source
    summary = replay(smoke(out, None, "hg-dagger"), run_dir, out / "hg-replay")
    online = [r for r in read_metrics(run_dir / "metrics.jsonl") if r["stage"] == "online"]
    text = (out / "hg-replay" / "replay.jsonl").read_text()
    lines = [json.loads(t) for t in text.splitlines()]
    assert [x["loss"] for x in lines] == [r["loss"] for r in online]
    assert summary["iterations"] == len(online) == 3
    assert all(math.isfinite(x["prequential_loss"]) for x in lines if x["episode_windows"])


def test_another_learner_is_scored_on_the_same_episodes(source):
    out, run_dir = source
    summary = replay(smoke(out, None, "drift-dagger"), run_dir, out / "drift-replay", iterations=2)
    text = (out / "drift-replay" / "replay.jsonl").read_text()
    lines = [json.loads(t) for t in text.splitlines()]
    assert [x["iteration"] for x in lines] == [1, 2]
    assert all(x["rank"] < 64 for x in lines)  # trained factored, below the smoke U-Net's 64
    assert summary["settings"]["algo"] == "drift-dagger"
    assert (out / "drift-replay" / "final.pt").exists()
    saved = json.loads((out / "drift-replay" / "summary.json").read_text())
    assert saved["iterations"] == 2 and saved["source"] == str(run_dir)


def test_a_source_without_online_episodes_is_refused(source, tmp_path):
    out, _ = source
    empty = tmp_path / "empty"
    no_online = dataclasses.replace(PRESETS["smoke"], online_iterations=0)
    run(dataclasses.replace(smoke(out, empty, "hg-dagger"), config=no_online))
    with pytest.raises(ValueError, match="holds no online episode"):
        replay(smoke(out, None, "drift-dagger"), empty, tmp_path / "r")


@pytest.mark.parametrize(
    ("online", "said", "fewer"),
    [("rank:8", "layer ranks [8]", True), ("rank:max-1", "layer ranks [9, 15, 31, 63]", False),
     ("rank:12", "layer ranks [10, 12]", True),
     ("lora:4", "LoRA adapters of rank 4", True)],
)  # fmt: skip
def test_online_changes_apply_at_the_switch(source, online, said, fewer):
    """A full-rank learner changed at the switch: rank-modulated (every layer at min(R, its
    full rank), or one below it: more numbers than dense) or with LoRA adapters."""
    out, run_dir = source
    name = online.replace(":", "-")
    plain = replay(smoke(out, None, "hg-dagger"), run_dir, out / "hg-replay", iterations=1)
    changed = replay(smoke(out, None, "hg-dagger"), run_dir, out / name, iterations=1,
                     bootstrap_from=out / "hg-replay" / "bootstrap", online=online)  # fmt: skip
    assert said in changed["online_change"]
    assert plain["online_change"] == "as its own run"

    def trainable(folder: str) -> int:
        return json.loads((out / folder / "replay.jsonl").read_text().splitlines()[0])["trainable"]

    assert (trainable(name) < trainable("hg-replay")) == fewer
    assert trainable(name) != trainable("hg-replay")


def test_reseeding_draws_other_batches(source):
    out, run_dir = source
    base = out / "hg-replay" / "bootstrap"
    runs = [replay(smoke(out, None, "hg-dagger"), run_dir, out / f"reseed-{k}", iterations=2,
                   bootstrap_from=base, online=f"reseed:{k}") for k in (1, 1, 2)]  # fmt: skip
    losses = [r["loss_mean"] for r in runs]
    assert losses[0] == losses[1] != losses[2]


@pytest.mark.parametrize("spec", ["rank:0", "lora", "bogus", "reseed:x"])
def test_a_bad_online_change_is_refused(source, tmp_path, spec):
    out, run_dir = source
    with pytest.raises(ValueError, match="online must be"):
        replay(smoke(out, None, "hg-dagger"), run_dir, tmp_path / "r", online=spec)


def _fake_replay(folder: Path, source: str, losses: list[float], preq: list[float],
                 successes: list[bool] | None, seeds: list[int] | None = None) -> Path:  # fmt: skip
    folder.mkdir(parents=True)
    lines = [{"iteration": i + 1, "loss": a, "prequential_loss": b, "ct_s": 10.0 * (i + 1)}
             for i, (a, b) in enumerate(zip(losses, preq, strict=True))]  # fmt: skip
    (folder / "replay.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    summary: dict = {"source": source}
    if successes is not None:
        seeds = seeds or list(range(100000, 100000 + len(successes)))
        summary |= {"eval_successes": successes, "eval_seeds": seeds}
    (folder / "summary.json").write_text(json.dumps(summary))
    return folder


def test_comparison_on_a_synthetic_tree_with_a_known_answer(tmp_path):
    from drift_experiments.replay import compare, comparison_table

    ref = _fake_replay(tmp_path / "ref", "/src", [1.0, 2.0, 4.0], [1.0, 1.0, 1.0],
                       [True] * 9 + [False])  # fmt: skip
    # twice the loss, half the prequential loss on iterations 2-3, 8 successes where ref has
    # 9: two pairs only ref wins, one only this one wins
    other = _fake_replay(tmp_path / "other", "/src", [2.0, 4.0, 8.0], [1.0, 0.5, 0.5],
                         [True] * 7 + [False, False, True])  # fmt: skip
    found = compare(ref, other, late_from=1)
    assert found.loss_ratio == pytest.approx(2.0)
    assert found.prequential_ratio == pytest.approx(0.5 ** (2 / 3))
    assert found.prequential_ratio_late == pytest.approx(0.5)
    assert found.paired is not None
    assert (found.paired.pairs, found.paired.a_successes, found.paired.b_successes) == (10, 8, 9)
    assert (found.paired.only_a, found.paired.only_b) == (1, 2)
    assert found.paired.p_value == pytest.approx(1.0)
    assert "| other | 3 | 2.000 |" in comparison_table(ref, [other], late_from=1)
    # evaluated on other seeds: only the common ones pair
    shifted = _fake_replay(tmp_path / "shifted", "/src", [1.0] * 3, [1.0] * 3, [False] * 10,
                           seeds=list(range(100005, 100015)))  # fmt: skip
    assert compare(ref, shifted).paired.pairs == 5  # type: ignore[union-attr]
    foreign = _fake_replay(tmp_path / "foreign", "/elsewhere", [1.0] * 3, [1.0] * 3, None)
    with pytest.raises(ValueError, match="not the same episodes"):
        compare(ref, foreign)


def test_pooled_comparison_on_a_synthetic_tree_with_a_known_answer(tmp_path):
    from drift_experiments.replay import pooled_table

    # source a: ref 9/10, "x" 7/10 (only ref 3, only x 1), prequential ratio 2
    a = tmp_path / "a"
    _fake_replay(a / "hg", "/a", [1.0] * 2, [1.0] * 2, [True] * 9 + [False])
    _fake_replay(a / "x", "/a", [1.0] * 2, [2.0] * 2, [True] * 6 + [False] * 3 + [True])
    # source b: ref 10/10, "x" 4/10 (only ref 6), prequential ratio 0.5; "y" not evaluated
    b = tmp_path / "b"
    _fake_replay(b / "hg", "/b", [1.0] * 2, [1.0] * 2, [True] * 10)
    _fake_replay(b / "x", "/b", [1.0] * 2, [0.5] * 2, [True] * 4 + [False] * 6)
    _fake_replay(b / "y", "/b", [1.0] * 2, [1.5] * 2, None)
    table = pooled_table([a, b])
    # pooled: 20 pairs, x 11, hg 19, only x 1, only hg 9: p = 2 (1 + 10) / 2**10
    assert "| x | 2 (2 evaluated) | 1.000 | 11 / 19 of 20 | 1 | 9 | 0.021 |" in table
    assert "| y | 1 (0 evaluated) | 1.500 | - | - | - | - |" in table
    with pytest.raises(ValueError, match="holds no 'hg' replay"):
        pooled_table([a, tmp_path / "b" / "x"])
