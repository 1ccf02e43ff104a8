"""A LoRA rank change re-injects only the layers whose clipped rank changes (as rank
modulation re-splits only those): the others keep their adapters, values and optimizer state.
"""

from __future__ import annotations

import torch
from policy_helpers import make_unet, optimize, rel_err, unet_inputs

import drift_policy as dp


def _trained_lora_unet() -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    """The (16, 32, 64) U-Net (layer ranks 3 to 64) with full-rank adapters, a few real Adam
    steps into training, so that every ``up`` is nonzero and has optimizer state."""
    model = make_unet()
    dp.inject_lora(model, rank=64)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    inputs = unet_inputs()
    optimize(opt, lambda: model(*inputs).square().mean(), 3)
    return model, opt


def test_only_the_layers_whose_rank_changes_are_re_injected():
    model, opt = _trained_lora_unet()
    inputs = unet_inputs()
    layers = dict(dp.lora_layers(model))
    assert {layer.max_rank for layer in layers.values()} == {3, 15, 16, 32, 64}
    before = {
        name: {
            "up": layer.up,
            "down": layer.down,
            "values": (layer.up.detach().clone(), layer.down.detach().clone()),
            "base": layer.base_weight.clone(),
            "exp_avg": opt.state[layer.up]["exp_avg"].clone(),
        }
        for name, layer in layers.items()
    }
    assert all(torch.count_nonzero(b["values"][0]) > 0 for b in before.values())
    with torch.no_grad():
        y = model(*inputs)

    changes = dp.set_lora_rank(model, 16, optimizer=opt)

    changed = {name for name, layer in layers.items() if layer.max_rank > 16}
    assert {c.name for c in changes} == changed and len(changed) == 19
    for name, layer in dp.lora_layers(model):
        b = before[name]
        if name in changed:  # merged, then a fresh adapter at rank 16 with fresh state
            assert layer.current_rank == 16 and torch.count_nonzero(layer.up) == 0
            assert layer.up is not b["up"] and layer.up not in opt.state
            assert not torch.equal(layer.base_weight, b["base"])
        else:  # untouched: the same tensors, values, base and Adam moments
            assert layer.current_rank == layer.max_rank <= 16
            assert layer.up is b["up"] and layer.down is b["down"]
            assert torch.equal(layer.up, b["values"][0]) and torch.equal(layer.down, b["values"][1])
            assert torch.equal(layer.base_weight, b["base"])
            assert torch.equal(opt.state[layer.up]["exp_avg"], b["exp_avg"])
    with torch.no_grad():
        assert rel_err(model(*inputs), y) < 1e-13
    # The optimizer holds exactly the model's trainable tensors, in the model's order.
    assert [id(p) for p in opt.param_groups[0]["params"]] == [
        id(p) for p in model.parameters() if p.requires_grad
    ]
    # The same rank again changes nothing at all.
    assert dp.set_lora_rank(model, 16, optimizer=opt) == []


def test_the_lora_scheduler_re_injects_only_the_largest_layers_on_a_small_step():
    model, opt = _trained_lora_unet()
    schedule = dp.RankSchedule("linear", r_max=64, r_min=60, total_epochs=4)
    scheduler = dp.RankScheduler(model, schedule, optimizer=opt, method="lora")
    scheduler.start()  # 64: every layer at its full rank already, nothing re-injected
    ups = {name: layer.up for name, layer in dp.lora_layers(model)}
    assert scheduler.step() == 63
    for name, layer in dp.lora_layers(model):
        assert (layer.up is ups[name]) == (layer.max_rank < 64), name
        assert layer.current_rank == min(63, layer.max_rank)
