"""The optimizer (and its LR scheduler) stays consistent across rank changes."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from policy_helpers import make_unet, optimize, rel_err, unet_inputs
from torch import nn

import drift_policy as dp
from drift_policy.optim import transport

BETAS = (0.9, 0.999)


def _train(model, opt, steps, inputs, sched=None):
    for _ in range(steps):
        opt.zero_grad()
        model(*inputs).square().mean().backward()
        opt.step()
        if sched is not None:
            sched.step()


def _trainable(model):
    return [p for p in model.parameters() if p.requires_grad]


@pytest.mark.parametrize("opt_cls", [torch.optim.Adam, torch.optim.AdamW, torch.optim.SGD])
@pytest.mark.parametrize("implementation", ["for-loop", "foreach", "fused"])
def test_groups_lr_scheduler_and_tensors_stay_consistent(opt_cls, implementation):
    model = make_unet()
    dp.modulate(model)
    inputs = unet_inputs()
    kwargs = {"momentum": 0.9} if opt_cls is torch.optim.SGD else {"amsgrad": True}
    kwargs |= (
        {"foreach": {"for-loop": False, "foreach": True}[implementation]}
        if (implementation != "fused")
        else {"fused": True}
    )
    opt = opt_cls(model.parameters(), lr=1e-3, weight_decay=0.01, **kwargs)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=2, gamma=0.5)
    hyper = {k: v for k, v in opt.param_groups[0].items() if k not in ("params", "lr")}
    steps = 0
    for rank in (40, 7, 64, 3, 20):
        _train(model, opt, 3, inputs, sched)
        steps += 3
        dp.set_rank(model, rank, optimizer=opt)
        assert len(opt.param_groups) == 1
        group = opt.param_groups[0]
        assert [id(p) for p in group["params"]] == [id(p) for p in _trainable(model)]
        assert group["lr"] == pytest.approx(1e-3 * 0.5 ** (steps // 2))
        assert {k: v for k, v in group.items() if k not in ("params", "lr")} == hyper
        live = {id(p) for p in group["params"]}
        assert all(id(p) in live for p in opt.state)  # no state of replaced tensors
    _train(model, opt, 1, inputs, sched)
    assert all(len(opt.state[p]) > 0 for p in _trainable(model))


def test_two_groups_new_factors_join_their_layer_group():
    model = make_unet()
    dp.modulate(model)
    adapted = {id(p) for _, layer in dp.modulated_layers(model) for p in layer.parameters()}
    rest = [p for p in model.parameters() if id(p) not in adapted]
    mine = [p for p in model.parameters() if id(p) in adapted]
    opt = torch.optim.Adam([{"params": mine, "lr": 1e-3}, {"params": rest, "lr": 5e-2}])
    dp.set_rank(model, 5, optimizer=opt)
    assert len(opt.param_groups) == 2
    assert opt.param_groups[0]["lr"] == 1e-3 and opt.param_groups[1]["lr"] == 5e-2
    now_adapted = {id(p) for _, layer in dp.modulated_layers(model) for p in layer.parameters()}
    assert {id(p) for p in opt.param_groups[0]["params"]} == now_adapted
    assert [id(p) for p in opt.param_groups[1]["params"]] == [id(p) for p in rest]


def _linear_loss_layer(seed=0, dtype=torch.float64, shape=(6, 9, 3)):
    """A conv layer (in, out, kernel) and a fixed target: the loss is linear in the weight, so
    its gradient is known exactly. The default is wide (9 x 18); (12, 20, 1) is tall."""
    torch.manual_seed(seed)
    c_in, c_out, kernel = shape
    layer = dp.modulate(nn.Conv1d(c_in, c_out, kernel).to(dtype))
    target = torch.randn(c_out, c_in, kernel, dtype=dtype)
    return layer, target


def _linear_loss(layer, target):
    return (layer.effective_weight() * target).sum()


def _grad_at(layer, target):
    tensors = list(layer.trainable_tensors().values())
    return dict(
        zip(
            layer.trainable_tensors(),
            torch.autograd.grad(_linear_loss(layer, target), tensors),
            strict=True,
        )
    )


@pytest.mark.parametrize("shape", [(6, 9, 3), (12, 20, 1)], ids=["wide", "tall"])
@pytest.mark.parametrize(
    ("dtype", "tol", "floor_tol", "down_tol"),
    [(torch.float64, 1e-10, 1e-12, 1e-8), (torch.float32, 1e-5, 1e-6, 1e-3)],
)
def test_adam_first_moments_carried_exactly_dense_to_factors_and_down(
    dtype, tol, floor_tol, down_tol, shape
):
    """The maps run in the parameters' dtype (float32 moments of float32 factors: exact to
    float32 rounding). Wide and tall weights: the long side's map differs from the short
    side's."""
    layer, target = _linear_loss_layer(dtype=dtype, shape=shape)
    net = nn.Sequential(layer)
    opt = torch.optim.Adam(net.parameters(), lr=1e-14, betas=BETAS)  # weights do not move
    k = 7
    optimize(opt, lambda: _linear_loss(layer, target), k)
    dp.set_rank(net, 5, optimizer=opt)
    true = _grad_at(layer, target)
    for key, param in layer.trainable_tensors().items():
        state = opt.state[param]
        assert int(state["step"]) == k
        assert rel_err(state["exp_avg"], (1 - BETAS[0] ** k) * true[key]) < tol, key
        # The carried second moment keeps Adam's bias-corrected v >= m^2.
        m_hat = state["exp_avg"] / (1 - BETAS[0] ** k)
        v_hat = state["exp_avg_sq"] / (1 - BETAS[1] ** k)
        assert (v_hat >= m_hat.square() * (1 - floor_tol)).all(), key
    optimize(opt, lambda: _linear_loss(layer, target), k)
    dp.set_rank(net, 2, optimizer=opt)
    true = _grad_at(layer, target)
    for key, param in layer.trainable_tensors().items():
        expected = (1 - BETAS[0] ** (2 * k)) * true[key]
        assert rel_err(opt.state[param]["exp_avg"], expected) < down_tol, key


@pytest.mark.parametrize("condition", [1.0, 1e6])
def test_moment_maps_solve_least_squares_like_pinv(condition):
    """The maps' least-squares solves take the normal equations only for near-orthogonal
    bases (trained factors) and the SVD pseudo-inverse otherwise: both agree with
    ``torch.linalg.pinv``, also where the normal equations would lose half the digits."""
    g = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(300, 40, generator=g, dtype=torch.float64))
    mix, _ = torch.linalg.qr(torch.randn(40, 40, generator=g, dtype=torch.float64))
    basis = (q * torch.logspace(0, -math.log10(condition), 40, dtype=torch.float64)) @ mix.t()
    basis = basis + 1e-3 * torch.randn(300, 40, generator=g, dtype=torch.float64) / condition
    target = torch.randn(300, 7, generator=g, dtype=torch.float64)
    expected = torch.linalg.pinv(basis)
    assert rel_err(transport.pseudo_inverse(basis), expected) < 1e-9
    assert rel_err(transport.least_squares(basis, target), expected @ target) < 1e-9


def test_sgd_momentum_carried_exactly():
    layer, target = _linear_loss_layer(1)
    net = nn.Sequential(layer)
    opt = torch.optim.SGD(net.parameters(), lr=1e-14, momentum=0.5)
    optimize(opt, lambda: _linear_loss(layer, target), 4)
    dp.set_rank(net, 4, optimizer=opt)
    true = _grad_at(layer, target)
    scale = sum(0.5**i for i in range(4))
    for key, param in layer.trainable_tensors().items():
        assert rel_err(opt.state[param]["momentum_buffer"], scale * true[key]) < 1e-10, key


def _weights(model):
    return [layer.effective_weight().detach().clone() for _, layer in dp.modulated_layers(model)]


def _next_update(model, opt_factory, state, inputs, moments=None):
    model = copy.deepcopy(model)
    opt = opt_factory(model.parameters())
    opt.load_state_dict(state)
    if moments is not None:
        dp.set_rank(model, 6, optimizer=opt, force=True, moments=moments)
    before = _weights(model)
    _train(model, opt, 1, inputs)
    return [b - a for a, b in zip(before, _weights(model), strict=True)]


@pytest.mark.parametrize(
    ("opt_factory", "project_max", "reset_min"),
    [
        (lambda p: torch.optim.SGD(p, lr=1e-3, momentum=0.9), 0.2, 0.6),
        (lambda p: torch.optim.Adam(p, lr=1e-4), 0.6, 0.9),
    ],
)
def test_resplit_at_same_rank_keeps_the_next_step(opt_factory, project_max, reset_min):
    """After a re-split at an unchanged rank the next weight update stays close to the update
    without a re-split when moments are carried, and not when they are reset. (It cannot be
    identical: the re-split moves to another factorisation of the same weight, and neither
    SGD on factors nor Adam's per-element scaling is invariant to that.)"""
    model = make_unet()
    dp.modulate(model, rank=6)
    inputs = unet_inputs()
    opt = opt_factory(model.parameters())
    _train(model, opt, 10, inputs)
    state = opt.state_dict()
    plain = _next_update(model, opt_factory, state, inputs)
    projected = _next_update(model, opt_factory, state, inputs, "project")
    reset = _next_update(model, opt_factory, state, inputs, "reset")

    def worst(updates):
        return max(float((a - b).norm() / b.norm()) for a, b in zip(updates, plain, strict=True))

    assert worst(projected) < project_max
    assert worst(reset) > reset_min
    assert worst(projected) < 0.5 * worst(reset)


def test_reset_policy_starts_fresh_state():
    model = make_unet()
    dp.modulate(model)
    inputs = unet_inputs()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    _train(model, opt, 3, inputs)
    changes = dp.set_rank(model, 4, optimizer=opt, moments="reset")
    replaced = {id(p) for c in changes for p in c.new.values()}
    assert replaced
    assert all(id(p) not in replaced for p in opt.state)
    untouched = [p for p in _trainable(model) if id(p) not in replaced]
    assert all(int(opt.state[p]["step"]) == 3 for p in untouched)
    _train(model, opt, 1, inputs)
    for p in _trainable(model):
        assert int(opt.state[p]["step"]) == (1 if id(p) in replaced else 4)


class _Odd(torch.optim.SGD):
    """SGD that also keeps a per-element state entry the helper knows nothing about."""

    def step(self, closure=None):
        super().step(closure)
        for group in self.param_groups:
            for p in group["params"]:
                self.state[p]["odd"] = torch.zeros_like(p)


def test_unknown_state_raises_before_any_change():
    model = make_unet()
    dp.modulate(model)
    opt = _Odd(model.parameters(), lr=1e-3)
    _train(model, opt, 1, unet_inputs())
    before = dp.ranks(model)
    with pytest.raises(dp.OptimizerStateError, match="odd"):
        dp.set_rank(model, 4, optimizer=opt)
    assert dp.ranks(model) == before
    dp.set_rank(model, 4, optimizer=opt, moments="reset")
    assert all(r == min(4, m) for r, m in dp.ranks(model).values())


def test_unknown_state_elsewhere_does_not_block_rank_changes():
    model = make_unet()
    dp.modulate(model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    _train(model, opt, 1, unet_inputs())
    norm = model.mid[0].conv1[1].weight  # a GroupNorm weight: never re-split
    opt.state[norm]["odd"] = torch.zeros_like(norm)
    dp.set_rank(model, 4, optimizer=opt)
    assert "odd" in opt.state[norm]
    assert max(r for r, _ in dp.ranks(model).values()) == 4


def test_layers_outside_the_optimizer_stay_outside():
    model = make_unet()
    dp.modulate(model)
    skip = {id(p) for p in model.down[1].parameters()}
    opt = torch.optim.Adam([p for p in model.parameters() if id(p) not in skip], lr=1e-3)
    dp.set_rank(model, 3, optimizer=opt)
    in_opt = {id(p) for p in opt.param_groups[0]["params"]}
    assert not in_opt & {id(p) for p in model.down[1].parameters()}
    assert {id(p) for p in model.down[2].parameters()} <= in_opt


def test_optimizer_state_dict_round_trip_after_rank_changes():
    model = make_unet()
    dp.modulate(model)
    inputs = unet_inputs()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for rank in (50, 9, 30):
        _train(model, opt, 2, inputs)
        dp.set_rank(model, rank, optimizer=opt)
    model_state, opt_state = copy.deepcopy(model.state_dict()), copy.deepcopy(opt.state_dict())
    fresh = dp.modulate(make_unet(seed=5))
    fresh.load_state_dict(model_state)
    fresh_opt = torch.optim.Adam(fresh.parameters(), lr=1e-3)
    fresh_opt.load_state_dict(opt_state)
    _train(model, opt, 2, inputs)
    _train(fresh, fresh_opt, 2, inputs)
    for a, b in zip(model.parameters(), fresh.parameters(), strict=True):
        assert rel_err(a, b) < 1e-12  # separate allocations may differ in the last bit


@pytest.mark.parametrize(
    "opt_factory",
    [
        lambda p: torch.optim.RMSprop(p, lr=1e-3, momentum=0.9, centered=True),
        lambda p: torch.optim.Adagrad(p, lr=1e-2),
        lambda p: torch.optim.NAdam(p, lr=1e-3),
        lambda p: torch.optim.RAdam(p, lr=1e-3),
        lambda p: torch.optim.Adam(p, lr=1e-3, fused=True),
    ],
)
def test_other_optimizers_with_known_state_are_carried(opt_factory):
    model = dp.modulate(make_unet())
    inputs = unet_inputs()
    opt = opt_factory(model.parameters())
    _train(model, opt, 2, inputs)
    dp.set_rank(model, 6, optimizer=opt)
    factored = [layer for _, layer in dp.modulated_layers(model) if not layer.is_dense]
    assert factored
    for layer in factored:
        for p in layer.trainable_tensors().values():
            state = opt.state[p]
            moments = [v for v in state.values() if isinstance(v, torch.Tensor) and v.dim() > 0]
            assert moments and all(torch.isfinite(v).all() for v in moments)
            assert all(v.shape == p.shape for v in moments)
    _train(model, opt, 1, inputs)
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_optimizer_with_unknown_state_is_refused():
    model = dp.modulate(make_unet())
    opt = torch.optim.Adamax(model.parameters(), lr=1e-3)  # exp_inf: no carrying rule
    _train(model, opt, 1, unet_inputs())
    with pytest.raises(dp.OptimizerStateError, match="exp_inf"):
        dp.set_rank(model, 4, optimizer=opt)


def test_rank_change_without_optimizer_warns_once_per_model(recwarn):
    model = dp.modulate(make_unet(), rank=8)  # modulating comes before building one: silent
    assert not [w for w in recwarn if issubclass(w.category, dp.DriftPolicyWarning)]
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    dp.set_rank(model, 6, optimizer=opt)
    assert not [w for w in recwarn if issubclass(w.category, dp.DriftPolicyWarning)]
    with pytest.warns(dp.DriftPolicyWarning, match="without optimizer=.*never sees the new"):
        dp.set_rank(model, 4)
    recwarn.clear()
    dp.set_rank(model, 3)
    dp.reorthonormalize(model)
    assert not [w for w in recwarn if issubclass(w.category, dp.DriftPolicyWarning)]
    other = dp.modulate(make_unet())
    with pytest.warns(dp.DriftPolicyWarning):  # once per model, not once per process
        dp.reorthonormalize(dp.set_rank(other, 5) and other)
    frozen = dp.modulate(make_unet()).requires_grad_(False)  # nothing trains: nothing to miss
    recwarn.clear()
    dp.set_rank(frozen, 4)
    assert not [w for w in recwarn if issubclass(w.category, dp.DriftPolicyWarning)]


def _policy_warnings(recwarn):
    return [w for w in recwarn if issubclass(w.category, dp.DriftPolicyWarning)]


def test_optimizer_none_says_there_is_none_and_silences_the_warning(recwarn):
    """A model loaded from a checkpoint to be re-modulated has no optimizer: optimizer=None
    says so, and nothing warns. Leaving the argument out still warns (it was not said)."""
    model = dp.modulate(make_unet())
    model.load_state_dict(dp.modulate(make_unet(seed=3)).state_dict())
    changes = dp.set_rank(model, 8, optimizer=None)
    dp.reorthonormalize(model, optimizer=None)
    dp.set_rank(model, 4, optimizer=None)
    assert changes and not _policy_warnings(recwarn)
    with pytest.warns(dp.DriftPolicyWarning, match="or optimizer=None if no optimizer holds"):
        dp.set_rank(model, 6)


def test_lora_rank_changes_follow_the_same_rule(recwarn):
    model = make_unet()
    dp.inject_lora(model, 8)  # before an optimizer exists: the usual order, silent
    dp.set_lora_rank(model, 4, optimizer=None)
    assert not _policy_warnings(recwarn)
    with pytest.warns(dp.DriftPolicyWarning, match="set_lora_rank replaced"):
        dp.set_lora_rank(model, 2)
    recwarn.clear()
    dp.merge_lora(model)  # the end of training: silent
    assert not _policy_warnings(recwarn)


def test_a_scheduler_without_an_optimizer_warns_unless_told_there_is_none(recwarn):
    schedule = dp.RankSchedule("linear", r_max=64, r_min=4, total_epochs=2)
    told = dp.modulate(make_unet())
    silent = dp.RankScheduler(told, schedule, optimizer=None)
    silent.start()
    silent.step()
    assert not _policy_warnings(recwarn)
    with pytest.warns(dp.DriftPolicyWarning, match="set_rank replaced"):
        unsaid = dp.RankScheduler(dp.modulate(make_unet()), schedule)
        unsaid.start()
        unsaid.step()
