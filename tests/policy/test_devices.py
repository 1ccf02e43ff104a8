"""The adapter on an accelerator: compute paths, every update path, rank changes, checkpoints.

These run on CUDA where a GPU is present and are skipped elsewhere;
``DRIFT_TEST_DEVICE=cpu`` runs them on the CPU (what ``benchmarks/gpu_check.py --device cpu``
does, so that their code runs before the first GPU does).
"""

from __future__ import annotations

import copy
import os

import pytest
import torch
from policy_helpers import make_unet, rel_err, unet_inputs

import drift_policy as dp
from drift_policy.modulation import paths, set_compute_path

_FORCED = os.environ.get("DRIFT_TEST_DEVICE")
DEVICES = [_FORCED] if _FORCED else (["cuda"] if torch.cuda.is_available() else [])
pytestmark = pytest.mark.skipif(not DEVICES, reason="no GPU (set DRIFT_TEST_DEVICE=cpu to run)")
DEVICE = DEVICES[0] if DEVICES else "cpu"


def _model(rank=12, dtype=torch.float32):
    model = dp.modulate(make_unet((32, 64, 128), dtype=dtype), rank=rank).to(DEVICE)
    inputs = tuple(t.to(DEVICE) for t in unet_inputs(batch=8, dtype=dtype))
    return model, inputs


def test_paths_agree_on_the_device():
    base, inputs = _model(dtype=torch.float64)
    grads = {}
    for path in paths.PATHS:
        model = copy.deepcopy(base)
        set_compute_path(model, path)
        model(*inputs).square().mean().backward()
        grads[path] = [p.grad for p in model.parameters()]
    for path in paths.PATHS[1:]:
        for a, b in zip(grads[path], grads["reference"], strict=True):
            assert rel_err(a, b) < 1e-10, path


@pytest.mark.parametrize("fused", [True, False])
def test_updates_are_seen_on_the_device(fused):
    model, inputs = _model()
    model.eval()
    with torch.no_grad():
        before = model(*inputs).clone()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2, fused=fused, foreach=not fused or None)
    model(*inputs).square().mean().backward()
    opt.step()
    for p in model.parameters():  # then an in-place .data write, as EMA helpers do
        p.data.mul_(1.01)
    with torch.no_grad():
        after = model(*inputs)
        expected = dp.demodulate(copy.deepcopy(model))(*inputs)
    assert rel_err(after, before) > 1e-3
    assert rel_err(after, expected) < 1e-5


def test_rank_changes_on_the_device_keep_the_function():
    model, inputs = _model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    with torch.no_grad():
        y0 = model(*inputs)
    for rank in (40, 5, 128, 20):
        dp.set_rank(model, rank, optimizer=opt)
        assert all(p.device.type == DEVICE for p in model.parameters())
        with torch.no_grad():
            assert rel_err(model(*inputs), y0) < 1e-5, rank
    model(*inputs).square().mean().backward()
    opt.step()


def test_plain_checkpoint_loads_on_the_device():
    plain = make_unet((32, 64, 128), dtype=torch.float32, seed=4)
    model, inputs = _model(rank=7)
    model.load_state_dict(plain.state_dict(), strict=True)
    with torch.no_grad():
        assert rel_err(model(*inputs), plain.to(DEVICE)(*inputs)) < 1e-5


def test_inference_mode_then_backward_on_the_device():
    model, inputs = _model()
    model.requires_grad_(False)
    with torch.inference_mode():
        model(*inputs)
    x = inputs[0].clone().requires_grad_()
    model(x, *inputs[1:]).square().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
