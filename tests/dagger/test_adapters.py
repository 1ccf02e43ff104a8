"""The adapter plan of each algorithm, on a real diffusion policy: the structure it starts
with, the rank through bootstrapping and after the switch to online adaptation, and a
rebuilt module that loads the checkpointed state."""

from __future__ import annotations

import pytest
import torch

import drift_policy as dp
from drift_policy.dagger import DaggerConfig
from drift_policy.dagger.adapters import DSR_SHARE, Structure, full_rank
from drift_policy.dagger.training import Trainer
from drift_policy.diffusion import DiffusionPolicy, PolicyConfig
from tests.optional import require_torchao

EPOCHS, R_MIN = 4, 4


def _policy() -> DiffusionPolicy:
    torch.manual_seed(0)
    config = PolicyConfig(
        action_dim=3, obs_shapes={"state": (5,)}, down_dims=(16, 32), diffusion_step_embed_dim=16
    )
    return DiffusionPolicy(config)


# (algo, decay): structure at the start, rank before epoch 1, rank after the switch.
CASES = [
    ("bc", "linear", Structure("none"), 32, 32),
    ("hg-dagger", "linear", Structure("none"), 32, 32),
    ("drift-dagger", "linear", Structure("modulation"), 32, R_MIN),
    ("drift-dagger", "none", Structure("modulation"), 32, R_MIN),
    ("drift-dagger-lora", "linear", Structure("none"), 32, R_MIN),
    ("drift-dagger-lora-sched", "linear", Structure("lora", 32), 32, R_MIN),
    ("drift-dagger-lora-sched", "none", Structure("lora", 32), 32, R_MIN),
    ("drift-dagger-qr", "linear", Structure("modulation"), 32, R_MIN),
    ("drift-dagger-mplo", "linear", Structure("modulation"), 32, R_MIN),
    ("drift-dagger-mplo", "none", Structure("modulation"), 32, R_MIN),
    ("drift-dagger-dsr", "linear", Structure("modulation"), 32, R_MIN),
    ("qlora-dagger", "linear", Structure("qlora", 32), 32, R_MIN),
]
# The structure the switch to online adaptation records (None: unchanged).
SWITCHED = {
    "drift-dagger-lora": Structure("lora", R_MIN),
    "drift-dagger-mplo": Structure("lora", R_MIN),
    "drift-dagger-dsr": Structure("modulation", timestep_share=DSR_SHARE),
}


@pytest.mark.parametrize(("algo", "decay", "structure", "first", "online"), CASES)
def test_each_plan_through_its_life_cycle(algo, decay, structure, first, online):
    if algo == "qlora-dagger":
        require_torchao()
    policy = _policy()
    assert full_rank(policy.noise_net) == 32
    config = DaggerConfig(
        algo=algo, offline_epochs=EPOCHS, r_min=R_MIN, decay=decay, tau=None, fused_adam=False
    )
    trainer = Trainer(config, policy, "noise_net", torch.device("cpu"))
    start = trainer.plan.start()
    assert start == structure
    trainer.start(start)
    assert trainer.rank() == first
    scheduled = algo not in ("bc", "hg-dagger", "drift-dagger-lora") and decay != "none"
    assert (trainer.scheduler is not None) == scheduled
    ranks = []
    for _ in range(EPOCHS):
        trainer.end_epoch()
        ranks.append(trainer.rank())
    changed = trainer.to_online().structure
    assert trainer.rank() == online
    if trainer.scheduler is not None:  # linear from 32 to 4 over 4 epochs
        assert ranks == [25, 18, 11, 4]
    assert changed == SWITCHED.get(algo)
    # Every trainable tensor is in the optimizer, in the module's order, in one group.
    trainable = [p for p in policy.parameters() if p.requires_grad]
    assert [id(p) for p in trainer.optimizer.param_groups[0]["params"]] == [
        id(p) for p in trainable
    ]
    assert len(trainer.optimizer.param_groups) == 1

    # A fresh policy with the recorded structure restores the same module and state.
    saved = trainer.state_dict()
    again = Trainer(config, _policy(), "noise_net", torch.device("cpu"))
    again.restore(changed or start, saved)
    assert again.rank() == online
    for (name, a), b in zip(
        policy.state_dict().items(), again.policy.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(b, a, rtol=0, atol=0, msg=name)
    if algo == "drift-dagger":
        assert dp.max_rank(again.module) == 32


def _layer_ranks(module: torch.nn.Module) -> dict[str, int]:
    return {n: m.current_rank for n, m in module.named_modules() if hasattr(m, "current_rank")}


@pytest.mark.parametrize("policy", ["relative", "energy"])
@pytest.mark.parametrize(
    ("algo", "decay"),
    [
        ("drift-dagger", "linear"),
        ("drift-dagger", "none"),
        ("drift-dagger-lora", "linear"),
        ("drift-dagger-lora-sched", "linear"),
        ("drift-dagger-mplo", "linear"),
    ],
)
def test_per_layer_rank_policies_through_each_plan(algo, decay, policy):
    config = DaggerConfig(
        algo=algo,
        offline_epochs=EPOCHS,
        r_min=R_MIN,
        decay=decay,
        tau=None,
        fused_adam=False,
        rank_policy=policy,
        final_share=0.6 if policy == "energy" else None,
    )
    policy_net = _policy()
    trainer = Trainer(config, policy_net, "noise_net", torch.device("cpu"))
    start = trainer.plan.start()
    trainer.start(start)
    for _ in range(EPOCHS):
        trainer.end_epoch()
    changed = trainer.to_online().structure
    module = trainer.module
    got = _layer_ranks(module)
    tops = {n: m.max_rank for n, m in module.named_modules() if hasattr(m, "max_rank")}
    assert set(got) == set(tops) and len(got) > 4
    if policy == "relative":  # each layer at R_MIN / 32 of its own full rank
        assert got == {n: max(1, -(-top * R_MIN // 32)) for n, top in tops.items()}
    else:  # not one rank for all, and below full rank everywhere it can be
        assert len(set(got.values())) > 1
        assert all(got[n] < tops[n] for n in got if tops[n] > 2)
    # Every trainable tensor is in the optimizer; a rebuilt trainer restores the same state.
    trainable = [p for p in policy_net.parameters() if p.requires_grad]
    assert [id(p) for p in trainer.optimizer.param_groups[0]["params"]] == [
        id(p) for p in trainable
    ]
    again = Trainer(config, _policy(), "noise_net", torch.device("cpu"))
    again.restore(changed or start, trainer.state_dict())
    assert _layer_ranks(again.module) == got
    for (name, a), b in zip(
        policy_net.state_dict().items(), again.policy.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(b, a, rtol=0, atol=0, msg=name)
