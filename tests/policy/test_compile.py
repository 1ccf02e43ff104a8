"""torch.compile: a compiled modulated model trains, changes rank and trains on, with the
gradients of eager mode (recompiling after a rank change is expected: new parameters)."""

from __future__ import annotations

import copy

import pytest
import torch
from policy_helpers import rel_err
from torch import nn

import drift_policy as dp


def _net() -> nn.Module:
    """A small Conv1d network (compiling a whole U-Net takes minutes on two cores)."""
    torch.manual_seed(0)
    return nn.Sequential(
        nn.Conv1d(4, 32, 5, padding=2),
        nn.GroupNorm(8, 32),
        nn.Mish(),
        nn.Conv1d(32, 32, 3, stride=2, padding=1),
        nn.Mish(),
        nn.Conv1d(32, 4, 1),
    ).double()


def _grads(model, inputs):
    model.zero_grad(set_to_none=True)
    loss = (model(*inputs) - 1.0).square().mean()
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in model.parameters()]


@pytest.mark.slow
def test_compiled_modulated_model_trains_changes_rank_and_trains_on():
    torch._dynamo.reset()
    eager = dp.modulate(_net(), rank=12)  # float64: the comparison is tight
    model = copy.deepcopy(eager)
    compiled = torch.compile(model)
    x = torch.randn(8, 4, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    inputs = (x,)
    opts = [torch.optim.Adam(m.parameters(), lr=3e-3) for m in (eager, model)]
    for rank in (12, 4):
        for m, opt in zip((eager, model), opts, strict=True):
            dp.set_rank(m, rank, optimizer=opt)
        model.load_state_dict(eager.state_dict())  # same weights: compare the gradients
        losses = []
        for step in range(4):
            loss_e, grads_e = _grads(eager, inputs)
            loss_c, grads_c = _grads(compiled, inputs)
            assert rel_err(loss_c, loss_e) < 1e-9, (rank, step)
            if step == 0:
                for a, b in zip(grads_c, grads_e, strict=True):
                    assert rel_err(a, b) < 1e-10, rank
            losses.append(float(loss_c))
            for opt in opts:
                opt.step()
        assert losses[-1] < losses[0], (rank, losses)  # the compiled model trains at this rank
    assert max(r for r, _ in dp.ranks(model).values()) == 4
