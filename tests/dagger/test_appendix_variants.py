"""The paper's appendix variants as the loop trains them, on a real diffusion policy and real
optimizer steps: QR keeps every factored layer orthonormal after each step without changing
its weight, MPLO trains rank-modulated layers offline and only LoRA adapters of rank r_min
online, DSR draws its online timesteps from the final denoising steps only."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import drift_policy as dp
from drift_policy.dagger import DaggerConfig
from drift_policy.dagger.adapters import DSR_SHARE, Structure
from drift_policy.dagger.training import Trainer
from drift_policy.diffusion import DiffusionPolicy, PolicyConfig
from drift_policy.exceptions import PolicyInputError
from tests.dagger.helpers import window_sampler

EPOCHS, R_MIN, T = 3, 4, 100
ONE_BATCH = 1e-3  # a pass this short over the sampler's windows is one optimizer step


def _policy() -> DiffusionPolicy:
    """A small diffusion policy in window_sampler()'s shapes (state (4,), actions (8, 3))."""
    torch.manual_seed(0)
    config = PolicyConfig(
        action_dim=3,
        obs_shapes={"state": (4,)},
        pred_horizon=8,
        action_horizon=4,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        num_train_timesteps=T,
    )
    policy = DiffusionPolicy(config)
    sampler = window_sampler()
    windows = sampler.gather(np.arange(len(sampler)))
    policy.fit_normalizer({"obs": windows["obs"], "action": windows["action"]})
    return policy


def _trainer(algo: str, decay: str = "linear") -> Trainer:
    config = DaggerConfig(
        algo=algo,
        offline_epochs=EPOCHS,
        r_min=R_MIN,
        decay=decay,
        tau=None,
        batch_size=8,
        lr=1e-2,
        fused_adam=False,
    )
    trainer = Trainer(config, _policy(), "noise_net", torch.device("cpu"))
    trainer.start(trainer.plan.start())
    return trainer


def _factored(module: torch.nn.Module) -> list[tuple[str, dp.RankModulated]]:
    return [(n, layer) for n, layer in dp.modulated_layers(module) if not layer.is_dense]


def _gap_from_orthonormal(layer: dp.RankModulated) -> float:
    """The largest entry of U^T U - I and Vh Vh^T - I."""
    u, vh = layer.u.detach(), layer.vh.detach()
    eye = torch.eye(u.shape[1], dtype=u.dtype)
    return max(float((u.t() @ u - eye).abs().max()), float((vh @ vh.t() - eye).abs().max()))


def _weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: layer.effective_weight().detach().clone() for n, layer in _factored(module)}


def test_qr_keeps_the_factors_orthonormal_after_every_step_and_the_weights_unchanged():
    trainer = _trainer("drift-dagger-qr")
    sampler, optimizer = window_sampler(), trainer.optimizer
    stepped: list[dict[str, torch.Tensor]] = []
    gaps: list[float] = []

    def after_adam(opt, args, kwargs):  # before the plan's re-orthonormalisation
        stepped.append(_weights(trainer.module))
        factored = _factored(trainer.module)
        gaps.append(max((_gap_from_orthonormal(layer) for _, layer in factored), default=0.0))

    optimizer.register_step_post_hook(after_adam)
    steps = 0
    for epoch in range(EPOCHS + 2):  # full rank, the decaying ranks, then r_min online
        for _ in range(3):
            assert trainer.train(sampler, ONE_BATCH).batches == 1
            steps += 1
            assert bool(_factored(trainer.module)) == (epoch > 0), epoch
            for name, layer in _factored(trainer.module):
                assert _gap_from_orthonormal(layer) < 1e-5, (steps, name)
                torch.testing.assert_close(
                    layer.effective_weight().detach(), stepped[-1][name], rtol=1e-5, atol=1e-6
                )
            # The optimizer trains exactly the current factors, with their moments carried.
            trainable = [p for p in trainer.policy.parameters() if p.requires_grad]
            assert [id(p) for p in optimizer.param_groups[0]["params"]] == [
                id(p) for p in trainable
            ]
            for _, layer in _factored(trainer.module):
                assert int(optimizer.state[layer.u]["step"]) == steps
        if epoch < EPOCHS:  # as the loop: the scheduler after every offline epoch, then the switch
            trainer.end_epoch()
        if epoch == EPOCHS - 1:
            trainer.to_online()
    assert trainer.rank() == R_MIN and len(stepped) == steps
    # Adam's steps did leave the factors off orthonormal: the re-orthonormalisation mattered.
    assert max(gaps) > 1e-3


def test_mplo_modulates_offline_and_trains_only_lora_adapters_of_r_min_online():
    trainer = _trainer("drift-dagger-mplo")
    sampler, module = window_sampler(), trainer.module
    assert trainer.scheduler is not None
    ranks = []
    for _ in range(EPOCHS):
        trainer.train(sampler, 1.0)
        assert dp.modulated_layers(module) and not dp.lora_layers(module)
        trainer.end_epoch()
        ranks.append(trainer.rank())
    assert ranks == [22, 13, R_MIN]  # linear from 32 to 4 over 3 epochs
    before = {n: layer.effective_weight().detach().clone() for n, layer in _factored(module)}
    change = trainer.to_online()
    assert change.structure == Structure("lora", R_MIN)
    assert trainer.scheduler is None  # nothing left to schedule (nor to checkpoint)
    assert not dp.modulated_layers(module)
    adapters = dict(dp.lora_layers(module))
    assert len(adapters) > 4
    assert all(layer.current_rank == min(R_MIN, layer.max_rank) for layer in adapters.values())
    # The switch keeps the trained weights: each base is the modulated layer's weight.
    for name, weight in before.items():
        torch.testing.assert_close(
            adapters[name].effective_weight().detach(), weight, rtol=1e-5, atol=1e-6
        )
    # Online only the adapters (and the biases, as in D(L)) train; the bases stay frozen.
    bases = {n: layer.base_weight.clone() for n, layer in adapters.items()}
    ups = {n: layer.up.detach().clone() for n, layer in adapters.items()}
    trainer.train(sampler, 1.0)
    assert not any(isinstance(m, torch.nn.Conv1d) for m in module.modules())  # all adapted
    for layer in adapters.values():
        trainable = {k for k, p in layer.named_parameters() if p.requires_grad}
        assert trainable == {"up", "down", "bias"} and "base_weight" in dict(layer.named_buffers())
    optimized = {id(p) for group in trainer.optimizer.param_groups for p in group["params"]}
    assert optimized == {id(p) for p in trainer.policy.parameters() if p.requires_grad}
    for name, layer in adapters.items():
        torch.testing.assert_close(layer.base_weight, bases[name], rtol=0, atol=0)
        assert not torch.equal(layer.up.detach(), ups[name]), name
    assert trainer.state_dict()["scheduler"] is None


def _record_training_timesteps(policy: DiffusionPolicy) -> list[int]:
    """The diffusion timesteps of every training forward of the U-Net (a forward hook)."""
    seen: list[int] = []

    def hook(module, args):
        if module.training and torch.is_grad_enabled():
            seen.extend(int(t) for t in args[1].reshape(-1))

    policy.noise_net.register_forward_pre_hook(hook)
    return seen


def test_dsr_draws_its_online_timesteps_from_the_final_denoising_steps_only():
    trainer = _trainer("drift-dagger-dsr")
    sampler = window_sampler()
    seen = _record_training_timesteps(trainer.policy)
    for _ in range(EPOCHS):
        trainer.train(sampler, 2.0)
        trainer.end_epoch()
    offline = list(seen)
    assert max(offline) >= T * DSR_SHARE  # offline: the whole schedule
    change = trainer.to_online()
    assert change.structure == Structure("modulation", timestep_share=DSR_SHARE)
    seen.clear()
    trainer.train(sampler, 4.0)
    limit = int(T * DSR_SHARE)  # 10 of 100: t in 0 .. 9
    assert len(seen) >= 40 and max(seen) < limit and len(set(seen)) > 3
    # A run resumed online (its structure from the checkpoint) draws from the same steps.
    again = Trainer(trainer.config, _policy(), "noise_net", torch.device("cpu"))
    again.restore(change.structure, trainer.state_dict())
    resumed = _record_training_timesteps(again.policy)
    again.train(sampler, 2.0)
    assert resumed and max(resumed) < limit


def test_the_timestep_share_is_checked():
    policy = _policy()
    sampler = window_sampler()
    batch = sampler.gather(np.arange(4))
    tensors = {
        "obs": {"state": torch.as_tensor(batch["obs"]["state"])},
        "action": torch.as_tensor(batch["action"]),
    }
    assert torch.isfinite(policy.compute_loss(tensors, timestep_share=0.01))  # 1 step: t = 0
    for bad in (0, -0.1, 1.5, float("nan"), True, "0.1"):
        with pytest.raises(PolicyInputError, match=r"timestep_share must be None or a number"):
            policy.compute_loss(tensors, timestep_share=bad)


def test_dsr_refuses_a_policy_whose_loss_takes_no_timestep_share():
    from tests.dagger.helpers import DeterministicPolicy

    config = DaggerConfig(algo="drift-dagger-dsr", offline_epochs=1, r_min=R_MIN)
    with pytest.raises(ValueError, match=r"drift-dagger-dsr passes \['timestep_share'\]"):
        Trainer(config, DeterministicPolicy(), "noise_net", torch.device("cpu"))
    # The others pass no keyword: any compute_loss(batch, generator) serves them.
    Trainer(DaggerConfig(algo="drift-dagger-qr", offline_epochs=1, r_min=R_MIN),
            DeterministicPolicy(), "noise_net", torch.device("cpu"))  # fmt: skip
