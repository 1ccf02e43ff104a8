"""Multiply-adds of a network's rank-modulated layers in one training step, plain against
modulated: what arithmetic alone lets the step save.

A modulated layer's forward and input gradient still run through its whole weight (the
frozen part is part of the function), so only the weight gradient and the optimizer shrink
with the rank; this count is therefore a floor for the step's ratio to plain on any machine
whose kernels cost what their arithmetic says. Normalisation, activations, the layers that
are not modulated and the optimizer are left out (they do not shrink either).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

import drift_policy as dp
from drift_policy.modulation import RankModulated, paths


def step_multiply_adds(net: torch.nn.Module, forward: Callable[[], object]) -> tuple[int, int, int]:
    """(plain, modulated, layer calls) of the modulated layers of ``net`` while ``forward``
    runs one training forward (the backward is counted from the same calls).

    Each call counts as plain ``m n P`` per forward, input gradient (when the input needs one)
    and weight gradient, and as modulated the cost of the compute path the layer's rule picks
    at its current rank (``drift_policy.modulation.paths``); a layer at full rank holds a dense
    weight and counts as plain.
    """
    calls: list[tuple[RankModulated, tuple[int, ...], bool]] = []

    def record(layer: torch.nn.Module, inputs: tuple) -> None:
        calls.append((layer, tuple(inputs[0].shape), inputs[0].requires_grad))

    hooks = [layer.register_forward_pre_hook(record) for _, layer in dp.modulated_layers(net)]
    try:
        forward()
    finally:
        for hook in hooks:
            hook.remove()
    if not calls:
        raise ValueError("step_multiply_adds: no modulated layer of net ran during forward")
    plain = modulated = 0
    for layer, shape, needs_dx in calls:
        m, n = layer.spec.matrix_shape
        dense = m * n * layer.spec.positions(shape) * (3 if needs_dx else 2)
        rank = int(layer.rank)
        if rank < min(m, n):
            costs = paths.training_costs(layer.spec, rank, shape, needs_dx)
            modulated += costs[paths.choose(layer.spec, rank, shape, needs_dx)]
        else:
            modulated += dense
        plain += dense
    return plain, modulated, len(calls)
