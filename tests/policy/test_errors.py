"""Bad input gets a clear exception naming the module and the value."""

from __future__ import annotations

import re

import pytest
import torch
from policy_helpers import make_unet
from torch import nn

import drift_policy as dp


def test_no_matching_layer():
    with pytest.raises(dp.NoModulatedLayerError, match="Sequential has no Conv1d"):
        dp.modulate(nn.Sequential(nn.Linear(3, 4), nn.ReLU()))
    with pytest.raises(dp.NoModulatedLayerError, match="exclude"):
        dp.modulate(nn.Sequential(nn.Conv1d(3, 4, 1)), exclude=("0",))
    with pytest.raises(dp.NoModulatedLayerError, match="modulate first"):
        dp.set_rank(nn.Sequential(nn.Conv1d(3, 4, 1)), 2)
    with pytest.raises(dp.NoModulatedLayerError):
        dp.max_rank(nn.Linear(2, 2))
    assert issubclass(dp.NoModulatedLayerError, ValueError)


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (0, "must be >= 1, got 0"),
        (-3, "must be >= 1, got -3"),
        (2.5, "must be an integer, got 2.5"),
        ("4", "must be an integer, got '4'"),
        (True, "must be an integer, got True"),
        (None, "must be an integer, got None"),
    ],
)
def test_rank_not_a_positive_integer(bad, message):
    model = dp.modulate(make_unet())
    with pytest.raises(dp.InvalidRankError, match=re.escape(f"set_rank: rank {message}")):
        dp.set_rank(model, bad)
    assert isinstance(dp.InvalidRankError("x"), ValueError)


def test_rank_above_every_layer():
    model = dp.modulate(make_unet())
    with pytest.raises(dp.InvalidRankError, match="65 is above the largest layer rank 64"):
        dp.set_rank(model, 65)
    with pytest.raises(dp.InvalidRankError, match="above the largest"):
        dp.modulate(make_unet(), rank=1000)


def test_numpy_integers_are_ranks():
    np = pytest.importorskip("numpy")
    model = dp.modulate(make_unet())
    dp.set_rank(model, np.int64(5), optimizer=None)
    assert max(r for r, _ in dp.ranks(model).values()) == 5


def test_modulating_twice():
    model = dp.modulate(make_unet())
    with pytest.raises(dp.AlreadyModulatedError, match="already holds adapted layers"):
        dp.modulate(model)
    lora = make_unet()
    dp.inject_lora(lora, rank=2)
    with pytest.raises(dp.AlreadyModulatedError):
        dp.modulate(lora)
    with pytest.raises(dp.AlreadyModulatedError):
        dp.inject_lora(model, rank=2)


def test_unsupported_layers_and_settings():
    class CustomConv(nn.Conv1d):
        def forward(self, x):
            return super().forward(x) * 2

    with pytest.raises(dp.UnsupportedLayerError, match=r"'0' \(CustomConv\).*own forward"):
        dp.modulate(nn.Sequential(CustomConv(2, 3, 1)))
    hooked = nn.Sequential(nn.Conv1d(2, 3, 1))
    hooked[0].register_forward_hook(lambda *a: None)
    with pytest.raises(dp.UnsupportedLayerError, match="hooks"):
        dp.modulate(hooked)
    weight_normed = nn.Sequential(torch.nn.utils.parametrizations.weight_norm(nn.Conv1d(2, 3, 1)))
    with pytest.raises(dp.UnsupportedLayerError, match="parametrized"):
        dp.modulate(weight_normed)
    with pytest.raises(dp.UnsupportedLayerError, match="lazy"):
        dp.modulate(nn.Sequential(nn.LazyConv1d(3, 1)))
    with pytest.raises(dp.UnsupportedLayerError, match="Conv2d"):
        dp.modulate(nn.Sequential(nn.Conv1d(2, 3, 1)), layers=(nn.Conv2d,))
    with pytest.raises(dp.UnsupportedLayerError, match="tuple of types"):
        dp.modulate(nn.Sequential(nn.Conv1d(2, 3, 1)), layers=())
    assert issubclass(dp.UnsupportedLayerError, TypeError)


def test_exclude_that_matches_nothing():
    with pytest.raises(dp.ExcludePatternError, match="'mid_blocks'"):
        dp.modulate(make_unet(), exclude=("mid_blocks",))
    with pytest.raises(dp.ExcludePatternError):
        dp.modulate(make_unet(), exclude=(3,))


def test_nan_weights_refuse_to_resplit():
    model = dp.modulate(make_unet())
    with torch.no_grad():
        model.mid[0].conv1[0].weight[0, 0, 0] = float("nan")
    with pytest.raises(dp.DriftPolicyError, match=r"'mid\.0\.conv1\.0'.*NaN"):
        dp.set_rank(model, 3, optimizer=None)


def test_bad_optimizer_arguments():
    model = dp.modulate(make_unet())
    with pytest.raises(dp.DriftPolicyError, match=r"torch\.optim\.Optimizer"):
        dp.set_rank(model, 3, optimizer=object())
    opt = torch.optim.Adam(model.parameters())
    with pytest.raises(ValueError, match="moments"):
        dp.set_rank(model, 3, optimizer=opt, moments="keep")
    assert max(r for r, _ in dp.ranks(model).values()) == 64  # nothing changed


def test_output_size_only_for_transposed():
    layer = dp.modulate(nn.Conv1d(2, 3, 1), rank=1)
    with pytest.raises(TypeError, match="output_size"):
        layer(torch.randn(1, 2, 4), output_size=[4])
