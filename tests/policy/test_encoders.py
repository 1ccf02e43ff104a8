"""Image encoders: the small GroupNorm CNN, torchvision's ResNet-18 with GroupNorm (tests marked
``vision``: they run in ``.venv-vision``, see the Makefile), spatial-softmax pooling, the errors
when torchvision is missing or broken, and real training steps of a pixel DiffusionPolicy."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from drift_policy.diffusion import DiffusionPolicy, PolicyConfig
from drift_policy.diffusion.encoders import ImageEncoder, SpatialSoftmax

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def torchvision():
    """torchvision, or a skip where it is not installed; under ``make test`` (which sets
    DRIFT_REQUIRE_VISION) a missing or broken torchvision fails instead of skipping."""
    try:
        import torchvision
    except Exception:
        if os.environ.get("DRIFT_REQUIRE_VISION"):
            raise
        pytest.skip('torchvision is not installed (pip install "drift-mvs[vision]")')
    return torchvision


def _norms(model: nn.Module) -> tuple[list[nn.GroupNorm], list[nn.Module]]:
    modules = list(model.modules())
    batch_norms = [m for m in modules if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    return [m for m in modules if isinstance(m, nn.GroupNorm)], batch_norms


# -- spatial softmax ---------------------------------------------------------------------


def test_spatial_softmax_returns_the_expected_coordinates_of_each_map():
    pool = SpatialSoftmax(2, keypoints=2)
    with torch.no_grad():  # keypoint k reads channel k
        pool.net.weight.copy_(torch.eye(2).view(2, 2, 1, 1))
        pool.net.bias.zero_()
    maps = torch.full((1, 2, 5, 9), -1e4)
    maps[0, 0, 1, 6] = 0.0  # row 1 of 5, column 6 of 9
    maps[0, 1, 4, 0] = 0.0
    out = pool(maps)
    assert out.shape == (1, 4)
    xs, ys = torch.linspace(-1, 1, 9), torch.linspace(-1, 1, 5)
    expected = torch.tensor([[xs[6], ys[1], xs[0], ys[4]]])
    assert torch.allclose(out, expected, atol=1e-6)
    # A uniform map gives the image centre.
    assert torch.allclose(pool(torch.zeros(3, 2, 4, 4)), torch.zeros(3, 4), atol=1e-6)


# -- the small CNN -----------------------------------------------------------------------


@pytest.mark.parametrize("pool", ["spatial_softmax", "avg"])
def test_cnn_encoder_shapes_groupnorm_and_no_batchnorm(pool):
    enc = ImageEncoder(3, 24, widths=(16, 32), pool=pool, keypoints=8)
    group_norms, batch_norms = _norms(enc)
    # The stem, two per block body, one per (strided) shortcut.
    assert batch_norms == [] and len(group_norms) == 1 + 2 * 2 + 2
    # Stride-2 stem and one stride-2 block per width: 84 -> 42 -> 21 -> 11.
    x = torch.rand(5, 3, 84, 84) * 2 - 1
    assert enc.blocks(enc.stem(x)).shape == (5, 32, 11, 11)
    out = enc(x)
    assert out.shape == (5, 24) and torch.isfinite(out).all()
    assert enc.head.proj.in_features == (16 if pool == "spatial_softmax" else 32)
    with pytest.raises(ValueError, match="pool"):
        ImageEncoder(3, 8, (8,), pool="max")
    with pytest.raises(ValueError, match="multiples of groups"):
        ImageEncoder(3, 8, (12,))


# -- torchvision's ResNet-18 with GroupNorm (the paper's encoder) ------------------------


@pytest.mark.vision
def test_resnet18_gn_is_torchvisions_resnet18_with_groupnorm(torchvision):
    from drift_policy.diffusion.encoders import ResNet18Encoder

    torch.manual_seed(0)
    enc = ResNet18Encoder(3, out_dim=64)
    group_norms, batch_norms = _norms(enc)
    assert batch_norms == []
    # ResNet-18 has 20 normalisation layers (the stem, two per basic block, three
    # downsampling shortcuts), each now GroupNorm with 16 channels per group (Chi et al.).
    assert len(group_norms) == 20
    assert all(g.num_groups == g.num_channels // 16 for g in group_norms)
    reference = torchvision.models.resnet18(weights=None)
    trunk_params = sum(p.numel() for n, p in reference.named_parameters() if not n.startswith("fc"))
    ours_trunk = sum(p.numel() for p in enc.trunk.parameters())
    assert ours_trunk == trunk_params == 11_176_512  # BatchNorm and GroupNorm: same affine size
    head = (512 * 32 + 32) + (64 * 64 + 64)  # 32 keypoints, then Linear(64, 64)
    assert sum(p.numel() for p in enc.parameters()) == trunk_params + head
    for size, grid in [(84, 3), (76, 3), (96, 3), (128, 4)]:
        x = torch.rand(2, 3, size, size) * 2 - 1
        assert enc.trunk(x).shape == (2, 512, grid, grid)
        assert enc(x).shape == (2, 64)
    avg = ResNet18Encoder(1, out_dim=10, pool="avg")
    assert avg.trunk[0].in_channels == 1 and avg(torch.rand(2, 1, 64, 64)).shape == (2, 10)


@pytest.mark.vision
def test_resnet18_gn_does_not_depend_on_the_batch(torchvision):
    from drift_policy.diffusion.encoders import ResNet18Encoder

    torch.manual_seed(0)
    enc = ResNet18Encoder(3, out_dim=16).train()
    x = torch.rand(4, 3, 64, 64) * 2 - 1
    # GroupNorm normalises each sample on its own: a sample's features do not depend on the
    # rest of the batch, in training mode too (BatchNorm's would).
    assert torch.allclose(enc(x)[:1], enc(x[:1]), atol=1e-5)


# -- errors when torchvision is missing or does not load -----------------------------------


def test_missing_or_broken_torchvision_gets_an_error_that_says_what_to_install(tmp_path):
    # A torchvision whose import fails the way PyPI's 0.28.0 does beside the CPU torch 2.13.0.
    package = tmp_path / "torchvision"
    package.mkdir()
    (package / "__init__.py").write_text(
        'raise RuntimeError("operator torchvision::nms does not exist")\n'
    )
    meta = tmp_path / "torchvision-0.28.0.dist-info"
    meta.mkdir()
    (meta / "METADATA").write_text("Metadata-Version: 2.1\nName: torchvision\nVersion: 0.28.0\n")
    code = f"""
import sys
sys.modules["torchvision"] = None  # first: as if not installed
from drift_policy.diffusion import DiffusionPolicy, PolicyConfig
config = PolicyConfig(action_dim=2, obs_shapes={{"cam": (3, 32, 32)}}, image_encoder="resnet18")
for case in ("missing", "broken"):
    try:
        DiffusionPolicy(config)
    except ImportError as error:
        print(case.upper(), error)
    sys.modules.pop("torchvision", None)
    sys.path.insert(0, {str(tmp_path)!r})  # then: the broken install
"""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env, timeout=300
    )
    assert result.returncode == 0, result.stderr
    missing, broken = result.stdout.splitlines()
    assert missing.startswith("MISSING") and broken.startswith("BROKEN")
    assert 'needs torchvision, which is not installed: pip install "drift-mvs[vision]"' in missing
    assert "torchvision 0.28.0 is installed but does not import beside torch" in broken
    assert "operator torchvision::nms does not exist" in broken
    assert "pip install torch==2.14.1 torchvision==0.29.1" in broken


def test_policy_config_names_bad_image_settings():
    shapes = {"cam": (3, 32, 32)}
    with pytest.raises(ValueError, match="image_encoder"):
        PolicyConfig(action_dim=2, obs_shapes=shapes, image_encoder="resnet50")
    with pytest.raises(ValueError, match="image_pool"):
        PolicyConfig(action_dim=2, obs_shapes=shapes, image_pool="max")


# -- real training steps with images -------------------------------------------------------


def _train_on_a_fixed_batch(encoder: str, steps: int, **image) -> tuple[list[float], dict]:
    torch.manual_seed(0)
    size = image.pop("size")
    crop = image.pop("crop")
    policy = DiffusionPolicy(
        PolicyConfig(
            action_dim=4,
            obs_shapes={"agent_pos": (4,), "viewpoint": (3, size, size)},
            down_dims=(32, 64),
            diffusion_step_embed_dim=32,
            image_encoder=encoder,
            crop_shape=(crop, crop),
            **image,
        )
    )
    g = torch.Generator().manual_seed(1)
    batch_size = 8
    images = (torch.rand(batch_size, 2, 3, size, size, generator=g) * 255).to(torch.uint8)
    pos = torch.rand(batch_size, 2, 4, generator=g)
    action = pos[:, -1:] + 0.05 * torch.randn(batch_size, 16, 4, generator=g)
    policy.fit_normalizer({"action": action, "agent_pos": pos})
    batch = {"obs": {"agent_pos": pos, "viewpoint": images}, "action": action}
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    first_conv = next(
        m for m in policy.obs_encoder.encoders["viewpoint"].modules() if isinstance(m, nn.Conv2d)
    )
    before = first_conv.weight.detach().clone()
    policy.train()
    losses = []
    for _ in range(steps):
        optimizer.zero_grad(set_to_none=True)
        # The same generator seed every step: the same noise, timesteps and crops, so the
        # objective is fixed and the loss must fall.
        loss = policy.compute_loss(batch, generator=torch.Generator().manual_seed(7))
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    changed = {"first_conv": float((first_conv.weight.detach() - before).abs().max())}
    return losses, changed


def test_training_step_with_images_through_the_cnn_encoder_lowers_the_loss():
    losses, changed = _train_on_a_fixed_batch(
        "cnn", steps=30, size=40, crop=32, image_widths=(8, 16), image_feature_dim=16
    )
    assert losses[-1] < 0.5 * losses[0], losses
    assert changed["first_conv"] > 0  # the image encoder trains with the U-Net


@pytest.mark.vision
def test_training_step_with_images_through_resnet18_lowers_the_loss(torchvision):
    losses, changed = _train_on_a_fixed_batch(
        "resnet18", steps=15, size=72, crop=64, image_feature_dim=32
    )
    assert losses[-1] < 0.5 * losses[0], losses
    assert changed["first_conv"] > 0
