"""Every compute path trains under ``torch.autocast``, with gradients as close to float32 as the
plain network's own (issue 15: bf16 autocast failed in the ``split_gemm`` backward).

CPU bfloat16 and float16 run everywhere; the CUDA cases run where a GPU is present
(``benchmarks/gpu_check.py`` runs this file there).
"""

from __future__ import annotations

import copy

import pytest
import torch
from policy_helpers import make_unet, unet_inputs

import drift_policy as dp
from drift_policy.modulation import paths, set_compute_path

CUDA = torch.cuda.is_available()
CASES = [("cpu", torch.bfloat16), ("cpu", torch.float16)]
CASES += [("cuda", torch.float16), ("cuda", torch.bfloat16)] if CUDA else []
IDS = [f"{d}-{str(t).removeprefix('torch.')}" for d, t in CASES]
# Normwise relative error of a whole network's outputs in 16 bits (7 or 10 mantissa bits):
# a few times the unit roundoff accumulated over some twenty layers.
TOLERANCE = {torch.bfloat16: 0.05, torch.float16: 0.01}


def _error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.float() - b.float()).norm() / b.float().norm().clamp_min(1e-30))


def _grads(model, inputs, target, device, dtype):
    model.zero_grad(set_to_none=True)
    with torch.autocast(device, dtype=dtype, enabled=dtype is not None):
        out = model(*inputs)
    assert out.dtype == (dtype or torch.float32)
    loss = (out.float() - target).square().mean()
    loss.backward()
    return torch.cat([p.grad.flatten() for p in model.parameters()])


def _setup(device):
    torch.manual_seed(0)
    plain = make_unet((32, 64, 128), dtype=torch.float32).to(device)
    inputs = tuple(t.to(device) for t in unet_inputs(batch=8, dtype=torch.float32))
    target = torch.randn(8, 8, 3, generator=torch.Generator().manual_seed(5)).to(device)
    return plain, inputs, target


@pytest.mark.parametrize(("device", "dtype"), CASES, ids=IDS)
def test_every_path_trains_under_autocast(device, dtype):
    plain, inputs, target = _setup(device)
    plain_error = _error(
        _grads(plain, inputs, target, device, dtype), _grads(plain, inputs, target, device, None)
    )
    model = dp.modulate(copy.deepcopy(plain), rank=16)
    for path in (*paths.PATHS, "auto"):
        set_compute_path(model, path)
        exact = _grads(model, inputs, target, device, None)
        low = _grads(model, inputs, target, device, dtype)
        error = _error(low, exact)
        assert torch.isfinite(low).all(), path
        # As close to float32 as the plain network's gradients under the same autocast (the
        # measured errors: bf16 0.015-0.016 for both, fp16 0.0017-0.0019).
        assert error < 1.5 * plain_error + torch.finfo(dtype).eps, (path, error, plain_error)


@pytest.mark.parametrize(("device", "dtype"), CASES, ids=IDS)
def test_inference_and_frozen_teacher_under_autocast(device, dtype):
    plain, inputs, _ = _setup(device)
    model = dp.modulate(copy.deepcopy(plain), rank=16).requires_grad_(False)
    plain.requires_grad_(False)
    for batch in (8, 1):  # both no-grad ways of computing (recomposed, factorised)
        sub = tuple(t[:batch] for t in inputs)
        with torch.no_grad(), torch.autocast(device, dtype=dtype):
            y = model(*sub)
            y_plain = plain(*sub)
        assert y.dtype == dtype
        assert _error(y, y_plain) < TOLERANCE[dtype]
    x = inputs[0].clone().requires_grad_()
    with torch.autocast(device, dtype=dtype):
        loss = model(x, *inputs[1:]).float().square().mean()
    loss.backward()
    x_plain = inputs[0].clone().requires_grad_()
    with torch.autocast(device, dtype=dtype):
        plain(x_plain, *inputs[1:]).float().square().mean().backward()
    assert _error(x.grad, x_plain.grad) < TOLERANCE[dtype]


def test_full_rank_under_autocast_is_the_plain_computation():
    plain, inputs, _ = _setup("cpu")
    model = dp.modulate(copy.deepcopy(plain))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(model(*inputs), plain(*inputs))
