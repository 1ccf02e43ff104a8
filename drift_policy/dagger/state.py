"""The run's counters: where a run is, and its running totals (checkpointed with it)."""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

from drift_policy.dagger.adapters import Structure


class RunLength(Protocol):
    """How long a run is (a DaggerConfig, or an example's preset)."""

    offline_epochs: int
    online_iterations: int


@dataclasses.dataclass
class RunState:
    """Progress and totals of one run."""

    structure: Structure  # what the adapted module holds now
    epochs_done: int = 0  # complete offline epochs
    iterations_done: int = 0  # complete online iterations
    labels_offline: int = 0  # expert labels in the demonstrations
    labels_online: int = 0  # expert labels recorded online so far
    interventions_total: int = 0  # gate firings so far
    online_successes: int = 0  # online rollouts that succeeded
    online_failures: int = 0
    ct_s: float = 0.0  # cumulative training time (the slowest process's, unit by unit)
    sessions: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # machine per part

    def is_complete(self, config: RunLength) -> bool:
        """Every epoch and iteration of ``config`` is done."""
        return (
            self.epochs_done >= config.offline_epochs
            and self.iterations_done >= config.online_iterations
        )

    def describe(self, config: RunLength) -> str:
        """Where the run stands, in words (for messages on resuming)."""
        if self.is_complete(config):
            return (
                f"complete ({self.epochs_done} offline epochs, {self.iterations_done} online "
                "iterations)"
            )
        if self.epochs_done < config.offline_epochs:
            return f"after offline epoch {self.epochs_done} of {config.offline_epochs}"
        return f"after online iteration {self.iterations_done} of {config.online_iterations}"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunState:
        fields = dict(data)
        fields["structure"] = Structure(**fields["structure"])
        return cls(**fields)
