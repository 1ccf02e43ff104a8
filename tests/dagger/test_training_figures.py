"""The trainer returns what it did as values: each training pass its figures
(:class:`UnitFigures`), each change of the trainable tensors its time and new structure
(:class:`Change`), with nothing carried from one call to the next; the figures make the
metrics fields they always made."""

from __future__ import annotations

import math

import pytest
import torch

from drift_policy.dagger import DaggerConfig, World
from drift_policy.dagger.adapters import Structure
from drift_policy.dagger.metrics import UnitFigures
from drift_policy.dagger.training import Change, Trainer
from tests.dagger.helpers import DeterministicPolicy, window_sampler

RECORD_FIELDS = ["batches", "batch_time_sum_s", "mbt_s", "loss", "train_time_s"]


def _trainer(algo: str) -> Trainer:
    config = DaggerConfig(
        algo=algo, offline_epochs=2, online_iterations=1, batch_size=8, lr=1e-3, r_min=4,
        decay="linear", eval_episodes=1, seed=0, fused_adam=False,
    )  # fmt: skip
    trainer = Trainer(config, DeterministicPolicy(torch.float32), "noise_net", torch.device("cpu"))
    trainer.start(trainer.plan.start())
    return trainer


def test_a_training_pass_returns_its_figures():
    sampler, trainer = window_sampler(), _trainer("drift-dagger")
    first = trainer.train(sampler, 1.0)
    assert isinstance(first, UnitFigures)
    assert first.batches == math.ceil(len(sampler) / 8)
    assert first.batch_time_sum_s > 0 and first.change_s == 0 and math.isfinite(first.loss)
    assert first.ct_s == first.train_time_s == first.batch_time_sum_s
    half = trainer.train(sampler, 0.5)  # its own figures, not a running sum
    assert half.batches == math.ceil(0.5 * len(sampler) / 8)
    assert half.loss != first.loss
    record = first.record()
    assert list(record) == RECORD_FIELDS
    assert record["mbt_s"] == first.batch_time_sum_s / first.batches
    assert record["train_time_s"] == first.batch_time_sum_s


def test_changes_return_their_time_and_structure():
    modulated = _trainer("drift-dagger")
    ranks = []
    for _ in range(2):
        change = modulated.end_epoch()  # linear 32 -> 18 -> 4
        assert isinstance(change, Change) and change.seconds > 0 and change.structure is None
        ranks.append(modulated.rank())
    assert ranks == [18, 4]
    assert modulated.to_online().structure is None  # the module keeps its structure
    full = _trainer("hg-dagger")
    assert full.end_epoch() == Change(0.0)  # no scheduler: nothing to change or time
    lora = _trainer("drift-dagger-lora")
    switch = lora.to_online()
    assert switch.structure == Structure("lora", 4) and switch.seconds > 0


def test_the_figures_add_the_changes_and_one_process_is_its_own_run():
    unit = UnitFigures(batches=4, batch_time_sum_s=2.0, loss=0.5)
    more = unit.plus_change(0.25).plus_change(0.5)
    assert (more.change_s, more.ct_s, more.train_time_s) == (0.75, 2.75, 2.0)
    assert unit.change_s == 0  # frozen: plus_change makes new figures
    assert more.over(World.single()) is more
    assert more.record() == {
        "batches": 4, "batch_time_sum_s": 2.0, "mbt_s": 0.5, "loss": 0.5, "train_time_s": 2.0,
    }  # fmt: skip


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"batches": 0}, r"batches must be >= 1, got 0"),
        ({"batch_time_sum_s": -1.0}, r"batch_time_sum_s must be finite and >= 0, got -1.0"),
        ({"loss": math.nan}, r"loss must be finite, got nan"),
        ({"change_s": math.inf}, r"change_s must be finite and >= 0, got inf"),
    ],
)
def test_impossible_figures_are_refused(fields, message):
    values = {"batches": 1, "batch_time_sum_s": 0.1, "loss": 0.2, **fields}
    with pytest.raises(ValueError, match=message):
        UnitFigures(**values)
