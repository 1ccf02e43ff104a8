"""The learning-rate warmup: the rate rises linearly over ``lr_warmup_steps`` optimizer steps,
in every param group (rank changes replace the trainable tensors), and a resumed run goes on
from the step it had reached."""

from __future__ import annotations

import pytest
import torch

from drift_policy.dagger import DaggerConfig
from drift_policy.dagger.training import Trainer
from tests.dagger.helpers import DeterministicPolicy, window_sampler

LR = 1e-3


def _trainer(algo: str = "hg-dagger", warmup: int = 10) -> Trainer:
    config = DaggerConfig(
        algo=algo, offline_epochs=2, online_iterations=1, batch_size=8, lr=LR, r_min=4,
        decay="linear", eval_episodes=1, seed=0, fused_adam=False, lr_warmup_steps=warmup,
    )  # fmt: skip
    trainer = Trainer(config, DeterministicPolicy(), "noise_net", torch.device("cpu"))
    trainer.start(trainer.plan.start())
    return trainer


def _steps(trainer: Trainer, count: int) -> None:
    """``count`` optimizer steps (one batch per pass)."""
    sampler = window_sampler()
    for _ in range(count):
        assert trainer.train(sampler, 8 / len(sampler)).batches == 1


def _rates(trainer: Trainer) -> set[float]:
    assert trainer.optimizer is not None
    return {group["lr"] for group in trainer.optimizer.param_groups}


def test_the_first_step_moves_by_the_warmed_up_rate():
    # Adam's first step moves every parameter with a gradient by the rate itself.
    for warmup, rate in ((0, LR), (1, LR), (4, LR / 4)):
        trainer = _trainer(warmup=warmup)
        before = [p.detach().clone() for p in trainer.policy.parameters()]
        _steps(trainer, 1)
        moved = max(
            float((p.detach() - b).abs().max())
            for p, b in zip(trainer.policy.parameters(), before, strict=True)
        )
        assert moved == pytest.approx(rate, rel=1e-4)


def test_the_rate_rises_linearly_then_holds():
    trainer = _trainer(warmup=4)
    seen = []
    for _ in range(6):
        _steps(trainer, 1)
        seen.append(_rates(trainer))
    assert seen == [{LR * (k / 4)} for k in (1, 2, 3, 4)] + [{LR}, {LR}]
    assert trainer.updates == 6


def test_every_group_warms_up_across_rank_changes():
    trainer = _trainer("drift-dagger", warmup=20)
    _steps(trainer, 2)
    trainer.end_epoch()  # a rank change: new trainable tensors in the optimizer
    _steps(trainer, 1)
    assert _rates(trainer) == {LR * (3 / 20)}


def test_a_resumed_run_goes_on_from_its_step():
    trainer = _trainer(warmup=10)
    _steps(trainer, 3)
    saved = trainer.state_dict()
    assert saved["updates"] == 3
    again = _trainer(warmup=10)
    again.restore(again.plan.start(), saved)
    _steps(again, 1)
    assert again.updates == 4 and _rates(again) == {LR * (4 / 10)}


def test_a_checkpoint_without_a_step_count_resumes_only_without_warmup():
    saved = _trainer(warmup=0).state_dict()
    del saved["updates"]  # as the code before the warmup wrote its checkpoints
    plain = _trainer(warmup=0)
    plain.restore(plain.plan.start(), saved)
    assert plain.updates == 0
    warmed = _trainer(warmup=10)
    with pytest.raises(ValueError, match="lr_warmup_steps=10"):
        warmed.restore(warmed.plan.start(), saved)
