"""The weight-space EMA (``drift_policy.EMA``): the exact average of the effective weights
through rank changes (against diffusers' ``EMAModel`` on a plain twin of the model, and against
the recomposing update), at the cost of the factors, resumable; and what diffusers' EMA does
with the same model once its rank changes."""

from __future__ import annotations

import copy
import warnings

import pytest
import torch
from diffusers.training_utils import EMAModel
from policy_helpers import make_unet, optimize, rel_err, unet_inputs
from torch import nn

import drift_policy as dp
from drift_policy.ema import EMA, plain_copy

LAYERS = (nn.Conv1d, nn.ConvTranspose1d)
SCHEDULE = [None, 40, 40, 12, 12, 3, 64, 20, 20, 20]  # down, up, full rank, down again


class RecomposingEMA:
    """The EMA as written before it worked at factor cost: recompose every effective weight,
    then blend."""

    def __init__(self, model, **kwargs):
        self.ema = EMA(model, **kwargs)

    @torch.no_grad()
    def update(self, model):
        weight = 1.0 - self.ema.decay()
        self.ema.step_count += 1
        targets = dict(self.ema.averaged.named_modules())
        for name, module in model.named_modules():
            target = targets[name]
            if isinstance(module, (dp.RankModulated, dp.LoRALayer)):
                target.weight.lerp_(module.effective_weight().detach(), weight)
                if module.bias is not None:
                    target.bias.lerp_(module.bias, weight)
                continue
            for key, param in module.named_parameters(recurse=False):
                getattr(target, key).lerp_(param, weight)
            for key, buffer in module.named_buffers(recurse=False):
                getattr(target, key).copy_(buffer)


class DiffusersOnPlainTwin:
    """diffusers' EMAModel on an ordinary copy of the model into which the model's effective
    weights are loaded before every step: an independent dense EMA of the effective weights.

    ``update_after_step=1``: diffusers counts the first step as 1 where Chi et al.'s EMA (and
    ours) count it as 0, so the warm-up ``1 - (1 + step) ** -power`` starts one step later."""

    def __init__(self, model, power):
        self.twin = plain_copy(model)
        self.ema = EMAModel(
            self.twin.parameters(), use_ema_warmup=True, power=power, update_after_step=1
        )
        self.decays = []

    @torch.no_grad()
    def update(self, model):
        self.twin.load_state_dict(dp.demodulate(copy.deepcopy(model)).state_dict())
        self.ema.step(self.twin.parameters())
        self.decays.append(self.ema.cur_decay_value)

    def averaged(self) -> dict[str, torch.Tensor]:
        names = [n for n, _ in self.twin.named_parameters()]
        return dict(zip(names, self.ema.shadow_params, strict=True))


def _step(model, opt, inputs):
    optimize(opt, lambda: model(*inputs).square().mean(), 1)


def test_the_average_stays_exact_through_rank_changes_against_diffusers_on_a_plain_twin():
    model = dp.modulate(make_unet((16, 32, 64)), layers=LAYERS)  # float64
    inputs = unet_inputs()
    ours = EMA(model, power=0.75)
    reference = DiffusersOnPlainTwin(model, power=0.75)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    seen_ranks = set()
    for rank in SCHEDULE:
        if rank is not None:
            dp.set_rank(model, rank, optimizer=opt)
        seen_ranks.add(max(r for r, _ in dp.ranks(model).values()))
        _step(model, opt, inputs)
        expected_decay = ours.decay()
        ours.update(model)
        reference.update(model)
        assert reference.decays[-1] == pytest.approx(expected_decay, rel=1e-12)
    assert {3, 12, 40, 64} <= seen_ranks and 0.5 < ours.decay() < 1
    mine = dict(ours.averaged.named_parameters())
    theirs = reference.averaged()
    assert mine.keys() == theirs.keys()
    for name, tensor in theirs.items():
        assert rel_err(mine[name], tensor) < 1e-12, name
    # An average, not the current weights.
    current = dict(dp.demodulate(copy.deepcopy(model)).named_parameters())
    assert max(rel_err(mine[n], current[n]) for n in mine) > 1e-3


def test_diffusers_ema_breaks_at_the_first_rank_change():
    """diffusers' EMAModel pairs its copies with ``model.parameters()`` by position; a rank
    change replaces each layer's weight by factors, so the lists no longer line up and the
    next step fails (a model whose shapes happened to broadcast would be mis-averaged)."""
    model = dp.modulate(make_unet((16, 32, 64)), layers=LAYERS)
    inputs = unet_inputs()
    theirs = EMAModel(model.parameters(), use_ema_warmup=True, power=0.75)
    ours = EMA(model, power=0.75)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    _step(model, opt, inputs)
    theirs.step(model.parameters())  # fine while the rank is the full rank
    ours.update(model)
    dp.set_rank(model, 8, optimizer=opt)
    _step(model, opt, inputs)
    shapes = [tuple(p.shape) for p in model.parameters()]
    shadows = [tuple(p.shape) for p in theirs.shadow_params]
    assert len(shapes) != len(shadows)
    assert sum(a != b for a, b in zip(shapes, shadows, strict=False)) > 10
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(RuntimeError, match="size of tensor"):
            theirs.step(model.parameters())
    ours.update(model)  # ours goes on
    assert ours.step_count == 2


@pytest.mark.parametrize("adapter", ["modulation", "lora", "none"])
def test_ema_equals_the_recomposing_ema_across_rank_changes(adapter):
    model = make_unet((16, 32, 64))  # float64: the two orders of operations agree to ~1e-15
    if adapter == "modulation":
        dp.modulate(model, layers=LAYERS)
    elif adapter == "lora":
        dp.inject_lora(model, rank=4, alpha=2.0, layers=LAYERS)
    inputs = unet_inputs()
    ours = EMA(model, power=0.75)
    reference = RecomposingEMA(model, power=0.75)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for rank in SCHEDULE:
        if rank is not None and adapter == "modulation":
            dp.set_rank(model, rank, optimizer=opt)
        elif rank is not None and adapter == "lora":
            dp.set_lora_rank(model, max(1, rank // 8), optimizer=opt)
        _step(model, opt, inputs)
        for ema in (ours, reference):
            ema.update(model)
    assert 0.5 < ours.decay() < 1  # the averages really blend, not copy
    a = dict(ours.averaged.named_parameters())
    b = dict(reference.ema.averaged.named_parameters())
    assert a.keys() == b.keys()
    for name in a:
        assert rel_err(a[name], b[name]) < 1e-12, name


def test_a_restored_ema_continues_as_the_uninterrupted_one_across_a_rank_change():
    def run(interrupt: bool):
        model = dp.modulate(make_unet((16, 32, 64)), layers=LAYERS)
        inputs, opt = unet_inputs(), None
        ema = EMA(model)
        for i, rank in enumerate((None, 20, 20, 6, 6)):
            if rank is not None:
                dp.set_rank(model, rank, optimizer=opt)
            opt = opt or torch.optim.SGD(model.parameters(), lr=1e-2)
            _step(model, opt, inputs)
            ema.update(model)
            if interrupt and i == 2:  # saved and loaded into an EMA built at another rank
                saved = copy.deepcopy(ema.state_dict())
                ema = EMA(model)
                ema.load_state_dict(saved)
        return ema

    whole, resumed = run(False), run(True)
    assert resumed.step_count == whole.step_count == 5
    for (name, a), (_, b) in zip(
        whole.averaged.state_dict().items(), resumed.averaged.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name


def test_the_averaged_copy_is_a_plain_model_in_eval_mode_without_gradients():
    model = dp.modulate(make_unet((16, 32, 64)), rank=8)
    ema = EMA(model)
    assert not [m for m in ema.averaged.modules() if isinstance(m, dp.RankModulated)]
    assert not ema.averaged.training
    assert not any(p.requires_grad for p in ema.averaged.parameters())
    assert dp.modulated_layers(model)  # the model itself keeps its layers
    inputs = unet_inputs()
    model.eval()
    with torch.no_grad():
        assert rel_err(ema.averaged(*inputs), model(*inputs)) < 1e-10


def test_bad_arguments_and_a_foreign_model_are_refused():
    model = make_unet((16, 32, 64))
    with pytest.raises(ValueError, match=r"min_decay <= max_decay < 1, got 0.0, 1.0"):
        EMA(model, max_decay=1.0)
    with pytest.raises(ValueError, match=r"power and inv_gamma must be > 0, got -1"):
        EMA(model, power=-1)
    with pytest.raises(ValueError, match=r"update_after_step must be >= 0, got -2"):
        EMA(model, update_after_step=-2)
    with pytest.raises(TypeError, match=r"model must be an nn.Module, got dict"):
        EMA({})  # type: ignore[arg-type]
    ema = EMA(model)
    other = make_unet((16, 32, 64))
    other.add_module("extra", nn.Linear(2, 2))
    before = copy.deepcopy(ema.averaged.state_dict())
    with pytest.raises(ValueError, match=r"module 'extra' has no counterpart"):
        ema.update(other)
    assert ema.step_count == 0  # nothing was written
    for name, tensor in ema.averaged.state_dict().items():
        assert torch.equal(tensor, before[name]), name
    with pytest.raises(KeyError, match=r"lacks \['step_count'\]"):
        ema.load_state_dict({"averaged": before})


def test_ema_update_makes_no_weight_sized_temporaries():
    """The update works at the cost of the factors: no m x n tensor is allocated per factored
    layer (the recomposing update allocated one per layer and step)."""
    model = dp.modulate(make_unet((32, 64, 128), dtype=torch.float32), rank=8)
    ema = EMA(model)
    ema.update(model)
    sizes = []

    from torch.utils._python_dispatch import TorchDispatchMode

    class Allocations(TorchDispatchMode):
        """Records the size of every tensor an op returns in new memory (views excluded)."""

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            flat = torch.utils._pytree.tree_leaves((args, kwargs))
            seen = {t.untyped_storage().data_ptr() for t in flat if isinstance(t, torch.Tensor)}
            for t in torch.utils._pytree.tree_leaves(out):
                if isinstance(t, torch.Tensor) and t.untyped_storage().data_ptr() not in seen:
                    sizes.append(t.numel())
            return out

    with Allocations():
        ema.update(model)
    largest = max((layer.matrix_shape[0] * layer.matrix_shape[1]) for _, layer in
                  dp.modulated_layers(model))  # fmt: skip
    factors = max(layer.u.numel() for _, layer in dp.modulated_layers(model) if not layer.is_dense)
    assert sizes and max(sizes) <= factors < largest
