"""The five algorithms of the paper's comparison, by keyword.

============================ ======================== ========================================
keyword                      online rollouts           trainable rank
============================ ======================== ========================================
``bc``                       the expert drives whole   full rank throughout
                             rollouts, every step is
                             labelled
``hg-dagger``                learner, expert gate      full rank throughout
``drift-dagger``             learner, expert gate      rank modulation: the scheduler lowers
                                                       the rank each offline epoch to r_min
                                                       (or r_min at the switch without one)
``drift-dagger-lora``        learner, expert gate      full rank offline; LoRA adapters of
                                                       rank r_min injected once at the switch
                                                       (the paper's D(L))
``drift-dagger-lora-sched``  learner, expert gate      LoRA from the start, merged and
                                                       re-injected at every scheduled rank
                                                       change (the paper's D(LR))
============================ ======================== ========================================

BC grows its dataset like the interactive methods (one expert rollout per iteration), as the
paper's BC baseline does.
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
    scheduled: bool  # whether the rank scheduler runs during bootstrapping


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm("bc", gated=False, adapter="none", scheduled=False),
        Algorithm("hg-dagger", gated=True, adapter="none", scheduled=False),
        Algorithm("drift-dagger", gated=True, adapter="modulation", scheduled=True),
        Algorithm("drift-dagger-lora", gated=True, adapter="lora", scheduled=False),
        Algorithm("drift-dagger-lora-sched", gated=True, adapter="lora", scheduled=True),
    )
}


def get_algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]
