"""Whatever updates the tensors, the next forward pass (in any grad mode) computes with them.

Issue 15: a cached recomposed weight, checked against version counters that fused Adam,
``p.data`` writes and ``vector_to_parameters`` do not bump, served stale outputs (0.3-0.5
relative error) with no error; and a cache filled under ``torch.inference_mode`` broke a
later backward pass. The reference here is the demodulated copy (ordinary layers holding the
current effective weights), which cannot be stale.
"""

from __future__ import annotations

import copy

import pytest
import torch
from diffusers.training_utils import EMAModel
from policy_helpers import (
    diffusers_inputs,
    make_diffusers_unet,
    make_unet,
    rel_err,
    unet_inputs,
)
from torch import nn

import drift_policy as dp


def _ours():
    model = dp.modulate(make_unet((16, 32, 64), dtype=torch.float32), rank=5)
    inputs = unet_inputs(dtype=torch.float32)
    return model, lambda m: m(*inputs)


def _diffusers():
    model = dp.modulate(make_diffusers_unet(dtype=torch.float32), rank=4)
    x, t = diffusers_inputs(dtype=torch.float32)
    return model, lambda m: m(x, t).sample


NETWORKS = {"ours": _ours, "diffusers": _diffusers}


def _optimizer_step(kind):
    def update(model, run):
        kwargs = {"fused": True} if kind == "fused" else {"foreach": kind == "foreach"}
        opt = torch.optim.Adam(model.parameters(), lr=1e-2, **kwargs)
        run(model).square().mean().backward()
        opt.step()

    return update


def _data_copy(model, run):
    for p in model.parameters():
        p.data.copy_(p.data * 1.1 + 0.01)


def _vector_to_parameters(model, run):
    vector = nn.utils.parameters_to_vector(model.parameters())
    nn.utils.vector_to_parameters(vector * 1.1, model.parameters())


def _load_state_dict(model, run):
    other = copy.deepcopy(model)
    with torch.no_grad():
        for p in other.parameters():
            p.mul_(0.9)
        for name, b in other.named_buffers():
            if name.endswith("w_frozen"):
                b.mul_(1.2)
    model.load_state_dict(other.state_dict())


def _no_grad_edit(model, run):
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))


def _diffusers_ema(model, run):
    """diffusers' EMAModel: ``copy_to`` writes ``param.data.copy_(...)`` (as ``restore``)."""
    other = copy.deepcopy(model)
    with torch.no_grad():
        for p in other.parameters():
            p.mul_(1.3)
    ema = EMAModel(other.parameters(), decay=0.5)
    ema.copy_to(model.parameters())


UPDATES = {
    "adam_fused": _optimizer_step("fused"),
    "adam_foreach": _optimizer_step("foreach"),
    "adam_for_loop": _optimizer_step("single"),
    "data_copy": _data_copy,
    "vector_to_parameters": _vector_to_parameters,
    "load_state_dict": _load_state_dict,
    "no_grad_edit": _no_grad_edit,
    "diffusers_ema_copy_to": _diffusers_ema,
}


@pytest.mark.parametrize("network", sorted(NETWORKS))
@pytest.mark.parametrize("update", sorted(UPDATES))
@pytest.mark.parametrize("mode", ["no_grad", "inference_mode", "grad"])
def test_next_forward_sees_every_update(network, update, mode):
    model, run = NETWORKS[network]()
    model.eval()
    context = {
        "no_grad": torch.no_grad,
        "inference_mode": torch.inference_mode,
        "grad": torch.enable_grad,
    }[mode]
    with context():
        before = run(model).detach().clone()  # anything a cache could keep is filled now
    UPDATES[update](model, run)
    with context():
        after = run(model).detach()
    reference = dp.demodulate(copy.deepcopy(model))
    with torch.no_grad():
        expected = run(reference)
    assert rel_err(after, before) > 1e-3  # the update changed the function
    assert rel_err(after, expected) < 1e-5


def test_inference_mode_then_autograd_as_for_a_plain_model():
    """A frozen modulated teacher that once ran under inference_mode later takes part in a
    loss whose input needs a gradient (issue 15: "Inference tensors cannot be saved")."""
    model, _ = _ours()
    model.requires_grad_(False).eval()
    plain = dp.demodulate(copy.deepcopy(model))
    sample, t, cond = unet_inputs(dtype=torch.float32)
    with torch.inference_mode():
        model(sample, t, cond)
        plain(sample, t, cond)
    grads = []
    for net in (model, plain):
        x = sample.clone().requires_grad_()
        net(x, t, cond).square().sum().backward()
        grads.append(x.grad)
    assert grads[0].abs().max() > 0
    assert rel_err(grads[0], grads[1]) < 1e-5


def test_trainable_model_after_inference_mode_trains():
    model, run = _ours()
    with torch.inference_mode():
        run(model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, fused=True)
    loss = run(model).square().mean()
    loss.backward()
    opt.step()
    assert all(p.grad is not None for p in model.parameters())


def test_set_rank_inside_inference_mode_leaves_trainable_tensors():
    model, run = _ours()
    with torch.inference_mode():
        dp.set_rank(model, 3, optimizer=None)
    assert not any(p.is_inference() for p in model.parameters())
    run(model).square().mean().backward()
    assert all(p.grad is not None for p in model.parameters())
