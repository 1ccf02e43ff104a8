"""The five algorithms of the paper's comparison, by keyword.

============================ ======================== ========================================
keyword                      online rollouts           trainable rank
============================ ======================== ========================================
``bc``                       the expert drives whole   full rank throughout
                             rollouts, every step is
                             labelled
``hg-dagger``                learner, expert gate      full rank throughout
``drift-dagger``             learner, expert gate      rank modulation: full rank offline,
                                                       r_min from the switch (by default); with
                                                       a decay, the scheduler lowers the rank
                                                       each offline epoch to r_min (the paper's
                                                       D(RR))
``drift-dagger-lora``        learner, expert gate      full rank offline; LoRA adapters of
                                                       rank r_min injected once at the switch
                                                       (the paper's D(L))
``drift-dagger-lora-sched``  learner, expert gate      LoRA from the start, merged and
                                                       re-injected at every scheduled rank
                                                       change (the paper's D(LR))
============================ ======================== ========================================

BC grows its dataset like the interactive methods (one expert rollout per iteration), as the
paper's BC baseline does.

``drift-dagger`` departs from the paper by default: bootstrapping at a decaying rank cost
success online at our scales (the learner that bootstraps at full rank and trains at r_min
online does not), so its default decay is ``"none"``; ``decay="sigmoid"`` (with ``tau=0.5``)
is the paper's D(RR).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

Adapter = Literal["none", "modulation", "lora"]


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """What one keyword means to the loop."""

    name: str
    gated: bool  # False: the expert drives every online rollout
    adapter: Adapter
    scheduled: bool  # whether the rank scheduler can run during bootstrapping
    # The decay a config without one gets: "none" for drift-dagger (full rank offline, r_min
    # at the switch); the paper's sigmoid for the others (only drift-dagger-lora-sched reads
    # it; the rest record it, as every run from before drift-dagger's default changed did).
    default_decay: str = "sigmoid"


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm("bc", gated=False, adapter="none", scheduled=False),
        Algorithm("hg-dagger", gated=True, adapter="none", scheduled=False),
        Algorithm(
            "drift-dagger", gated=True, adapter="modulation", scheduled=True, default_decay="none"
        ),
        Algorithm("drift-dagger-lora", gated=True, adapter="lora", scheduled=False),
        Algorithm("drift-dagger-lora-sched", gated=True, adapter="lora", scheduled=True),
    )
}


def get_algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]
