"""The settings of one DAgger run, every field checked at construction."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch

from drift_policy.dagger import seeds
from drift_policy.dagger.algorithms import Algorithm, get_algorithm
from drift_policy.dagger.gate import ExpertGate
from drift_policy.rank_policies import POLICY_NAMES
from drift_policy.schedules import DECAYS


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
    """Everything that defines a run (the examples' presets fill it in).

    Seeds come from :mod:`drift_policy.dagger.seeds`: online rollout ``j`` (from 1) resets
    with ``10_000 + 1_000 * seed + j``; evaluation episode ``k`` with ``100_000 + k``
    (``eval_split="validation"``) or ``200_000 + k`` (``"test"``, the default).
    """

    algo: str = "drift-dagger"
    offline_epochs: int = 100
    online_iterations: int = 100
    batch_size: int = 256
    lr: float = 1e-4
    # Optimizer steps over which the learning rate rises linearly from lr / warmup to lr
    # (0: lr from the first step). Chi et al.'s diffusion policy and LeRobot's warm up over 500.
    lr_warmup_steps: int = 0
    online_epochs: float = 1.0  # passes over the whole dataset after each rollout
    r_min: int = 256
    r_max: int | None = None  # None: the adapted module's largest layer rank
    # A RankSchedule decay, "none" (full rank offline, r_min at the switch), or None: the
    # algorithm's default (drift-dagger: "none"; the others: the paper's "sigmoid"). The
    # config holds the resolved name.
    decay: str | None = None
    tau: float | None = 0.5  # the sigmoid and exponential decays' rate (others ignore it)
    full_rank_margin: int = 0
    rank_policy: str = "uniform"  # a drift_policy.rank_policies name: uniform, relative, energy
    final_share: float | None = None  # the energy policy's share at r_min (None: 0.9)
    lora_alpha: float = 1.0
    gate: ExpertGate = dataclasses.field(default_factory=ExpertGate)
    takeover_steps: int = 16
    gate_reference: str | None = None
    eval_every: int = 20  # online iterations between evaluations (0: only at the end)
    eval_episodes: int = 50
    eval_split: seeds.Split = "test"
    eval_after_offline: bool = True
    ema_power: float | None = 0.75  # None: no EMA (the learner acts with its own weights)
    seed: int = 0
    device: str = "cpu"
    fused_adam: bool = True

    def __post_init__(self) -> None:
        algorithm = get_algorithm(self.algo)
        if self.decay is None:
            object.__setattr__(self, "decay", algorithm.default_decay)
        for name in ("offline_epochs", "batch_size", "r_min", "takeover_steps", "eval_episodes"):
            self._require(
                name, _is_int(getattr(self, name)) and getattr(self, name) >= 1, "an int >= 1"
            )
        for name in (
            "online_iterations",
            "eval_every",
            "full_rank_margin",
            "seed",
            "lr_warmup_steps",
        ):
            self._require(
                name, _is_int(getattr(self, name)) and getattr(self, name) >= 0, "an int >= 0"
            )
        r_max = self.r_max
        self._require(
            "r_max", r_max is None or (_is_int(r_max) and r_max >= 1), "None or an int >= 1"
        )
        if r_max is not None and self.r_min > r_max:
            raise ValueError(f"DaggerConfig: r_min={self.r_min} is above r_max={r_max}")
        for name in ("lr", "online_epochs", "lora_alpha"):
            value = getattr(self, name)
            self._require(
                name,
                _is_number(value) and value > 0 and math.isfinite(value),
                "a finite number > 0",
            )
        if self.decay != "none" and self.decay not in DECAYS:
            raise ValueError(
                f"DaggerConfig: decay must be 'none' or one of {DECAYS}, got {self.decay!r}"
            )
        if self.rank_policy not in POLICY_NAMES:
            raise ValueError(
                f"DaggerConfig: rank_policy must be one of {POLICY_NAMES}, got {self.rank_policy!r}"
            )
        share = self.final_share
        if share is not None and (
            self.rank_policy != "energy" or not (_is_number(share) and 0 < share < 1)
        ):
            raise ValueError(
                "DaggerConfig: final_share must be None or, with rank_policy 'energy', a number "
                f"in (0, 1), got {share!r} (rank_policy {self.rank_policy!r})"
            )
        tau = self.tau
        tau_ok = tau is None or (_is_number(tau) and tau > 0 and math.isfinite(tau))
        self._require("tau", tau_ok, "None or a finite number > 0")
        if self.decay in ("sigmoid", "exponential") and tau is None:
            raise ValueError(f"DaggerConfig: the {self.decay} decay needs tau, got None")
        if not isinstance(self.gate, ExpertGate):
            raise ValueError(f"DaggerConfig: gate must be an ExpertGate, got {self.gate!r}")
        reference = self.gate_reference
        self._require("gate_reference", reference is None or isinstance(reference, str), "a str")
        if self.eval_split not in seeds.SPLITS:
            raise ValueError(
                f"DaggerConfig: eval_split must be one of {seeds.SPLITS}, got {self.eval_split!r}"
            )
        for name in ("eval_after_offline", "fused_adam"):
            self._require(name, isinstance(getattr(self, name), bool), "a bool")
        power = self.ema_power
        power_ok = power is None or (_is_number(power) and 0 < power <= 1)
        self._require("ema_power", power_ok, "None or a number in (0, 1]")
        self._check_device()
        try:
            seeds.check_disjoint(self.seed, self.online_iterations, self.eval_episodes)
        except ValueError as error:
            raise ValueError(f"DaggerConfig: {error}") from None

    def _require(self, name: str, ok: bool, what: str) -> None:
        if not ok:
            raise ValueError(f"DaggerConfig: {name} must be {what}, got {getattr(self, name)!r}")

    def _check_device(self) -> None:
        if not isinstance(self.device, str):
            raise ValueError(f"DaggerConfig: device must be a str, got {self.device!r}")
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as error:
            raise ValueError(
                f"DaggerConfig: device {self.device!r} is not a torch device"
            ) from error

    @property
    def algorithm(self) -> Algorithm:
        return get_algorithm(self.algo)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["gate"] = dataclasses.asdict(self.gate)
        return out
