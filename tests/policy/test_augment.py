"""Random-crop augmentation: centre crop in eval, seeded random crops in training (one position
per frame, as Chi et al.), and the crop as the observation encoder and the policy apply it."""

from __future__ import annotations

import pytest
import torch

import drift_policy as dp
from drift_policy.diffusion import DiffusionPolicy, ObservationEncoder, PolicyConfig
from drift_policy.diffusion.augment import RandomCrop, center_crop, crop_size, random_crop

H, W = 20, 24


def _position_images(batch: int, frames: int) -> torch.Tensor:
    """(B, T, 2, H, W) float images whose channel 0 holds the row and channel 1 the column of
    each pixel (plus a per-image offset in channel 0), so a crop tells where it was taken."""
    rows = torch.arange(H, dtype=torch.float32).view(H, 1).expand(H, W)
    cols = torch.arange(W, dtype=torch.float32).view(1, W).expand(H, W)
    image = torch.stack([rows, cols])
    tag = 1000.0 * torch.arange(batch * frames, dtype=torch.float32).view(batch, frames, 1, 1, 1)
    return image.expand(batch, frames, 2, H, W) + tag * torch.tensor([1.0, 0.0]).view(2, 1, 1)


def _offsets(crops: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Top and left position of each crop of _position_images."""
    top = crops[..., 0, 0, 0] % 1000.0
    left = crops[..., 1, 0, 0]
    return top.long(), left.long()


def test_crop_size_accepts_int_and_pairs_and_names_bad_values():
    assert crop_size(84) == (84, 84)
    assert crop_size((76, 80)) == (76, 80)
    for bad in (0, -3, (84,), (84, 0), (84.0, 84), True, "84"):
        with pytest.raises(ValueError, match="crop size"):
            crop_size(bad)


def test_center_crop_is_the_centre_window_and_deterministic():
    images = _position_images(3, 2)
    out = center_crop(images, (15, 17))
    assert out.shape == (3, 2, 2, 15, 17)
    # An odd margin leaves the extra row or column at the bottom and right.
    top, left = _offsets(out)
    assert torch.all(top == 2) and torch.all(left == 3)
    assert torch.equal(out, images[..., 2:17, 3:20])
    assert torch.equal(center_crop(images, (16, 18)), images[..., 2:18, 3:21])
    assert torch.equal(center_crop(images, (15, 17)), out)


def test_random_crop_windows_are_exact_in_bounds_and_cover_every_position():
    images = _position_images(400, 2)
    g = torch.Generator().manual_seed(0)
    out = random_crop(images, (16, 18), g)
    assert out.shape == (400, 2, 2, 16, 18) and out.dtype == images.dtype
    top, left = _offsets(out)
    assert int(top.min()) == 0 and int(top.max()) == H - 16
    assert int(left.min()) == 0 and int(left.max()) == W - 18
    # Every one of the 5 x 7 positions occurs (800 draws: each expected about 23 times).
    positions = set(zip(top.flatten().tolist(), left.flatten().tolist(), strict=True))
    assert len(positions) == (H - 16 + 1) * (W - 18 + 1)
    # Each crop is exactly the input's window at its position.
    for b, t in [(0, 0), (17, 1), (399, 0)]:
        i, j = int(top[b, t]), int(left[b, t])
        assert torch.equal(out[b, t], images[b, t, :, i : i + 16, j : j + 18])


def test_random_crop_is_seeded_and_draws_one_position_per_frame():
    images = _position_images(64, 2)
    a = random_crop(images, 12, torch.Generator().manual_seed(5))
    b = random_crop(images, 12, torch.Generator().manual_seed(5))
    c = random_crop(images, 12, torch.Generator().manual_seed(6))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # Chi et al.'s rule: the frames of one sample are cropped independently. With 9 x 13
    # positions two frames share one by chance 1 time in 117; nearly all pairs differ.
    top, left = _offsets(a)
    same = (top[:, 0] == top[:, 1]) & (left[:, 0] == left[:, 1])
    assert int(same.sum()) <= 4


def test_random_crop_keeps_uint8_and_flat_batches():
    images = (torch.rand(5, 3, H, W) * 255).to(torch.uint8)
    out = random_crop(images, (H, W), torch.Generator().manual_seed(0))
    assert out.dtype == torch.uint8 and torch.equal(out, images)  # full size: the image
    # The channel-last view the DAgger loop passes (a permuted (B, T, H, W, C) array).
    hwc = (torch.rand(4, 2, H, W, 3) * 255).to(torch.uint8)
    chw = hwc.permute(0, 1, 4, 2, 3)
    g = torch.Generator().manual_seed(1)
    assert torch.equal(random_crop(chw, 10, g), random_crop(chw.contiguous(), 10, g.manual_seed(1)))
    assert random_crop(images[:0], 10, g).shape == (0, 3, 10, 10)


def test_crop_errors_name_the_sizes():
    images = torch.zeros(2, 3, 16, 16)
    with pytest.raises(dp.PolicyInputError, match=r"\(17, 10\).*\(16, 16\)"):
        random_crop(images, (17, 10))
    with pytest.raises(dp.PolicyInputError, match="larger"):
        center_crop(images, 20)
    with pytest.raises(dp.PolicyInputError, match=r"\(\.\.\., C, H, W\)"):
        center_crop(torch.zeros(16, 16), 8)


def test_random_crop_module_switches_with_train_and_eval():
    crop = RandomCrop((16, 18))
    images = _position_images(32, 2)
    assert list(crop.state_dict()) == []
    crop.eval()
    assert torch.equal(
        crop(images, torch.Generator().manual_seed(0)), center_crop(images, (16, 18))
    )
    crop.train()
    g = torch.Generator().manual_seed(3)
    assert torch.equal(crop(images, g), random_crop(images, (16, 18), g.manual_seed(3)))
    assert not torch.equal(crop(images, g.manual_seed(3)), center_crop(images, (16, 18)))


def _encoder() -> ObservationEncoder:
    torch.manual_seed(0)
    return ObservationEncoder(
        {"pos": (3,), "cam": (3, 24, 24)},
        obs_horizon=2,
        image_feature_dim=8,
        image_widths=(8, 16),
        crop_shape=(20, 20),
    )


def test_observation_encoder_crops_at_random_in_training_and_at_the_centre_in_eval():
    enc = _encoder()
    obs = {"pos": torch.randn(6, 2, 3), "cam": torch.rand(6, 2, 3, 24, 24) * 2 - 1}
    cnn = enc.encoders["cam"]

    def by_hand(images: torch.Tensor) -> torch.Tensor:
        feats = cnn(images.reshape(12, 3, 20, 20)).reshape(6, 2, 8)
        return torch.cat([obs["pos"], feats], dim=-1).reshape(6, -1)

    enc.eval()
    with torch.no_grad():
        assert torch.allclose(enc(obs), by_hand(center_crop(obs["cam"], 20)), atol=1e-6)
        enc.train()
        g = torch.Generator().manual_seed(11)
        trained = enc(obs, g)
        expected = by_hand(random_crop(obs["cam"], 20, torch.Generator().manual_seed(11)))
        assert torch.allclose(trained, expected, atol=1e-6)
        assert not torch.allclose(trained, by_hand(center_crop(obs["cam"], 20)), atol=1e-3)
    with pytest.raises(ValueError, match="crop_shape"):
        ObservationEncoder({"cam": (3, 16, 16)}, obs_horizon=2, crop_shape=(20, 20))


def _pixel_policy(crop_shape=(20, 20)) -> tuple[DiffusionPolicy, dict, torch.Tensor]:
    torch.manual_seed(0)
    policy = DiffusionPolicy(
        PolicyConfig(
            action_dim=3,
            obs_shapes={"agent_pos": (3,), "viewpoint": (3, 24, 24)},
            down_dims=(16, 32),
            diffusion_step_embed_dim=16,
            image_feature_dim=8,
            image_widths=(8, 16),
            crop_shape=crop_shape,
        )
    )
    g = torch.Generator().manual_seed(1)
    obs = {
        "agent_pos": torch.rand(8, 2, 3, generator=g),
        "viewpoint": (torch.rand(8, 2, 3, 24, 24, generator=g) * 255).to(torch.uint8),
    }
    action = torch.rand(8, 16, 3, generator=g)
    policy.fit_normalizer({"action": action, "agent_pos": obs["agent_pos"]})
    return policy, obs, action


def _encode_centre_by_hand(policy: DiffusionPolicy, obs: dict) -> torch.Tensor:
    """The policy's condition computed step by step: normalise, centre crop, encode."""
    enc = policy.obs_encoder
    images = center_crop(obs["viewpoint"].float() / 255 * 2 - 1, 20)
    feats = enc.encoders["viewpoint"](images.reshape(-1, 3, 20, 20)).reshape(8, 2, -1)
    pos = policy.normalizer.normalize("agent_pos", obs["agent_pos"])
    return torch.cat([pos, feats], dim=-1).reshape(8, -1)


def test_policy_crops_at_random_in_training_and_at_the_centre_in_eval():
    policy, obs, action = _pixel_policy()
    batch = {"obs": obs, "action": action}
    with torch.no_grad():
        policy.train()
        seeded = [policy._encode(obs, torch.Generator().manual_seed(s)) for s in (3, 3, 4)]
        assert torch.equal(seeded[0], seeded[1]) and not torch.allclose(seeded[0], seeded[2])
        loss = [float(policy.compute_loss(batch, torch.Generator().manual_seed(3))) for _ in "ab"]
        assert loss[0] == loss[1]
        policy.eval()
        centre = _encode_centre_by_hand(policy, obs)
        for seed in (3, 4):
            assert torch.allclose(policy._encode(obs, torch.Generator().manual_seed(seed)), centre)
        assert not torch.allclose(seeded[0], centre, atol=1e-3)
    a = policy.predict_action(obs, torch.Generator().manual_seed(0))
    b = policy.predict_action(obs, torch.Generator().manual_seed(0))
    assert torch.equal(a, b) and a.shape == (8, 8, 3)


def test_policy_config_checks_the_crop():
    shapes = {"agent_pos": (3,), "viewpoint": (3, 24, 24)}
    for bad in [(30, 20), (20, 25), (20,), (0, 20), 20.0]:
        with pytest.raises(ValueError, match="crop_shape"):
            PolicyConfig(action_dim=3, obs_shapes=shapes, crop_shape=bad)
    assert PolicyConfig(action_dim=3, obs_shapes=shapes, crop_shape=(24, 20)).crop_shape == (24, 20)
