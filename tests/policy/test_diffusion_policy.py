"""The reference diffusion policy: U-Net shapes, normalisation, DDPM training, DDIM sampling,
EMA across rank changes, checkpoints, and input errors."""

from __future__ import annotations

import pytest
import torch

import drift_policy as dp
from drift_policy.diffusion import (
    EMA,
    ConditionalUnet1D,
    DiffusionPolicy,
    PolicyConfig,
    RangeNormalizer,
)

STATE, ACTION = 4, 3


def _config(images=True, **kw):
    shapes = {"state": (STATE,)}
    if images:
        shapes["image"] = (3, 16, 16)
    return PolicyConfig(
        action_dim=ACTION,
        obs_shapes=shapes,
        down_dims=(32, 64),
        image_widths=(8, 16),
        diffusion_step_embed_dim=32,
        **kw,
    )


def _data(n=32, seed=0, images=True):
    g = torch.Generator().manual_seed(seed)
    state = torch.rand(n, 2, STATE, generator=g) * 4 - 1
    # Actions depend on the state: a learnable mapping.
    base = state[:, -1, :ACTION].unsqueeze(1)
    action = base + 0.1 * torch.arange(16).view(1, 16, 1) / 16
    obs = {"state": state}
    if images:
        obs["image"] = (torch.rand(n, 2, 3, 16, 16, generator=g) * 255).to(torch.uint8)
    return obs, action


def _fitted(images=True, seed=0):
    torch.manual_seed(seed)
    policy = DiffusionPolicy(_config(images))
    obs, action = _data(images=images)
    policy.fit_normalizer({"action": action, "state": obs["state"]})
    return policy, obs, action


def test_unet_shapes_and_errors():
    net = ConditionalUnet1D(3, 5, (16, 32, 64), diffusion_step_embed_dim=16)
    y = net(torch.randn(2, 8, 3), torch.tensor([1, 2]), torch.randn(2, 5))
    assert y.shape == (2, 8, 3)
    assert net(torch.randn(2, 8, 3), 7, torch.randn(2, 5)).shape == (2, 8, 3)
    with pytest.raises(dp.PolicyInputError, match="divisible by 4"):
        net(torch.randn(2, 6, 3), 1, torch.randn(2, 5))
    with pytest.raises(dp.PolicyInputError, match=r"global_cond must be \(2, 5\)"):
        net(torch.randn(2, 8, 3), 1, torch.randn(2, 4))
    with pytest.raises(ValueError, match="down_dims"):
        ConditionalUnet1D(3, 5, (12, 30))


def test_normalizer_round_trip_and_constant_dims():
    norm = RangeNormalizer({"a": 3})
    data = torch.tensor([[0.0, 5.0, 2.0], [4.0, 5.0, -2.0], [2.0, 5.0, 0.0]])
    with pytest.raises(dp.PolicyInputError, match="not fitted"):
        norm.normalize("a", data)
    norm.fit({"a": data})
    z = norm.normalize("a", data)
    assert z[:, 0].tolist() == [-1.0, 1.0, 0.0] and z[:, 2].tolist() == [1.0, -1.0, 0.0]
    assert z[:, 1].tolist() == [0.0, 0.0, 0.0]  # constant: centred, not blown up
    assert torch.allclose(norm.unnormalize("a", z), data)
    with pytest.raises(dp.PolicyInputError, match="NaN"):
        norm.fit({"a": torch.tensor([[float("nan"), 0.0, 0.0]])})


@pytest.mark.parametrize("images", [False, True])
def test_training_lowers_the_loss(images):
    policy, obs, action = _fitted(images)
    batch = {"obs": obs, "action": action}

    def held_out_loss():  # the same noise and diffusion steps every time
        with torch.no_grad():
            return policy.compute_loss(batch, generator=torch.Generator().manual_seed(99)).item()

    before = held_out_loss()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(40):
        loss = policy.compute_loss(batch, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = held_out_loss()
    assert after < 0.6 * before, (before, after)


def test_predict_action_shapes_range_and_determinism():
    policy, obs, action = _fitted()
    policy.eval()
    single = {k: v[0] for k, v in obs.items()}
    a = policy.predict_action(single, generator=torch.Generator().manual_seed(3))
    b = policy.predict_action(single, generator=torch.Generator().manual_seed(3))
    c = policy.predict_action(single, generator=torch.Generator().manual_seed(4))
    assert a.shape == (8, ACTION)
    assert torch.equal(a, b) and not torch.equal(a, c)
    batch = policy.predict_action({k: v[:5] for k, v in obs.items()})
    assert batch.shape == (5, 8, ACTION)
    flat = action.reshape(-1, ACTION)
    low, high = flat.min(0).values, flat.max(0).values
    assert ((batch >= low - 1e-5) & (batch <= high + 1e-5)).all()  # clipped samples stay in range


def test_modulated_policy_checkpoint_and_ema_across_rank_changes():
    policy, obs, action = _fitted(images=False)
    dp.modulate(policy.noise_net)
    ema = EMA(policy, power=0.75)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    layer_name = "noise_net.mid.0.conv1.0"
    expected = None
    for rank in (64, 20, 20, 5):
        dp.set_rank(policy.noise_net, rank, optimizer=opt)
        loss = policy.compute_loss({"obs": obs, "action": action}, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        decay = ema.decay()
        ema.update(policy)
        current = dict(policy.named_modules())[layer_name].effective_weight().detach()
        expected = current.clone() if expected is None else decay * expected + (1 - decay) * current
    averaged = dict(ema.averaged.named_modules())[layer_name]
    assert isinstance(averaged, torch.nn.Conv1d)
    assert torch.allclose(averaged.weight, expected, rtol=1e-5, atol=1e-7)
    assert 0 < ema.decay() < 1
    single = {k: v[0] for k, v in obs.items()}
    ema_action = ema.averaged.predict_action(single, generator=torch.Generator().manual_seed(1))
    assert ema_action.shape == (8, ACTION) and torch.isfinite(ema_action).all()
    # The whole policy (normaliser and ranks included) restores into a fresh one.
    fresh = DiffusionPolicy(_config(images=False))
    dp.modulate(fresh.noise_net)
    fresh.load_state_dict(policy.state_dict())
    policy.eval()
    fresh.eval()
    one = policy.predict_action(single, generator=torch.Generator().manual_seed(2))
    two = fresh.predict_action(single, generator=torch.Generator().manual_seed(2))
    assert torch.allclose(
        one, two, rtol=1e-5, atol=1e-6
    )  # separate allocations may differ in the last bit


def test_input_errors():
    policy, obs, action = _fitted()
    with pytest.raises(dp.PolicyInputError, match="'image' is missing"):
        policy.compute_loss({"obs": {"state": obs["state"]}, "action": action})
    with pytest.raises(dp.PolicyInputError, match=r"action must be \(B, 16, 3\)"):
        policy.compute_loss({"obs": obs, "action": action[:, :8]})
    bad = obs["state"].clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(dp.PolicyInputError, match="'state' holds NaN"):
        policy.compute_loss({"obs": {**obs, "state": bad}, "action": action})
    nan_action = action.clone()
    nan_action[1, 2, 0] = float("inf")
    with pytest.raises(dp.PolicyInputError, match="action holds NaN"):
        policy.compute_loss({"obs": obs, "action": nan_action})
    with pytest.raises(dp.PolicyInputError, match=r"'state' must be \(B, \*\(2, 4\)\)"):
        policy.predict_action({"state": obs["state"][:, :1], "image": obs["image"][:, :1]})
    unfitted = DiffusionPolicy(_config())
    with pytest.raises(dp.PolicyInputError, match="not fitted"):
        unfitted.compute_loss({"obs": obs, "action": action})
    with pytest.raises(ValueError, match="exceeds pred_horizon"):
        PolicyConfig(action_dim=2, obs_shapes={"s": (2,)}, obs_horizon=10)


def test_observation_encoder_mlp_and_cnn_shapes_and_gradients():
    from drift_policy.diffusion import ObservationEncoder

    enc = ObservationEncoder(
        {"state": (5,), "wrist": (3, 12, 12)},
        obs_horizon=2,
        state_feature_dim=7,
        image_feature_dim=9,
        image_widths=(8, 16),
    )
    assert enc.feature_dim == 16 and enc.out_dim == 32
    obs = {"state": torch.randn(4, 2, 5), "wrist": torch.rand(4, 2, 3, 12, 12) * 2 - 1}
    out = enc(obs)
    assert out.shape == (4, 32)
    out.square().sum().backward()
    assert all(p.grad is not None for p in enc.parameters())
    # Per-sample: changing one sample's image changes only that sample's features.
    other = {"state": obs["state"], "wrist": obs["wrist"].clone()}
    other["wrist"][1] = 0.0
    changed = (enc(other) - enc(obs)).abs().sum(1).detach()
    assert changed[1] > 0 and torch.all(changed[[0, 2, 3]] == 0)
    with pytest.raises(ValueError, match="shape"):
        ObservationEncoder({"depth": (1, 4)}, obs_horizon=2)


def _reference_policy(hidden):
    torch.manual_seed(0)
    config = PolicyConfig(
        action_dim=ACTION,
        obs_shapes={"pose": (ACTION,), "state": (STATE,)},
        down_dims=(32, 64),
        diffusion_step_embed_dim=32,
        action_reference="pose",
        relative_action_dims=(0, 1),  # dim 2 (a gripper, say) stays absolute
        hidden_state_dims=hidden,
    )
    policy = DiffusionPolicy(config)
    g = torch.Generator().manual_seed(1)
    pose = torch.rand(64, 2, ACTION, generator=g) * 2 - 1
    state = torch.rand(64, 2, STATE, generator=g)
    action = pose[:, -1:] + 0.05 * torch.randn(64, 16, ACTION, generator=g)
    policy.fit_normalizer({"obs": {"pose": pose, "state": state}, "action": action})
    return policy, pose, state, action


def test_action_reference_and_hidden_state_dims():
    # The normaliser sees the relative targets in the relative dims, the absolute ones else.
    policy, pose, state, action = _reference_policy(hidden={"pose": (0, 1, 2)})
    relative = action - pose[:, -1:] * torch.tensor([1.0, 1.0, 0.0])
    flat = relative.reshape(-1, ACTION)
    mid = (flat.max(0).values + flat.min(0).values) / 2
    torch.testing.assert_close(policy.normalizer.action_offset, mid)
    # The pose is hidden from the network: moving it moves the predicted chunk by the same
    # amount in the relative dims and not at all in the absolute one.
    policy.eval()
    obs = {"pose": pose[:4], "state": state[:4]}
    shift = torch.tensor([0.3, -0.2, 0.5])
    moved = {"pose": pose[:4] + shift, "state": state[:4]}
    with torch.no_grad():
        a = policy.predict_action(obs, generator=torch.Generator().manual_seed(2))
        b = policy.predict_action(moved, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(b - a, (shift * torch.tensor([1.0, 1.0, 0.0])).expand_as(a))
    # A visible state dimension does change the prediction.
    nudged = {"pose": pose[:4], "state": state[:4] + 0.5}
    with torch.no_grad():
        c = policy.predict_action(nudged, generator=torch.Generator().manual_seed(2))
    assert (c - a).abs().max() > 1e-4
    # Without hiding, the network sees the pose and the shift is not a pure translation.
    seen, pose, state, _ = _reference_policy(hidden=None)
    seen.eval()
    with torch.no_grad():
        a = seen.predict_action(
            {"pose": pose[:4], "state": state[:4]}, torch.Generator().manual_seed(2)
        )
        b = seen.predict_action(
            {"pose": pose[:4] + shift, "state": state[:4]}, torch.Generator().manual_seed(2)
        )
    assert ((b - a) - shift * torch.tensor([1.0, 1.0, 0.0])).abs().max() > 1e-4
    with pytest.raises(dp.PolicyInputError, match="action_reference"):
        seen.fit_normalizer({"action": action[:, 0], "pose": pose[:, 0], "state": state[:, 0]})


def test_reference_and_hidden_dims_are_checked():
    base = {"action_dim": ACTION, "obs_shapes": {"pose": (ACTION,), "state": (STATE,)}}
    with pytest.raises(ValueError, match="action_reference 'state'"):
        PolicyConfig(**base, action_reference="state")
    with pytest.raises(ValueError, match="relative_action_dims"):
        PolicyConfig(**base, relative_action_dims=(0,))
    with pytest.raises(ValueError, match="relative_action_dims"):
        PolicyConfig(**base, action_reference="pose", relative_action_dims=(3,))
    with pytest.raises(ValueError, match=r"hidden_state_dims\['state'\]"):
        PolicyConfig(**base, hidden_state_dims={"state": (4,)})
    with pytest.raises(ValueError, match=r"hidden_state_dims\['nope'\]"):
        PolicyConfig(**base, hidden_state_dims={"nope": (0,)})
