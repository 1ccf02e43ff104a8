"""The algorithms of the paper's comparison and of its appendix, by keyword.

============================ ======================== ========================================
keyword                      online rollouts           trainable rank
============================ ======================== ========================================
``bc``                       the expert drives whole   full rank throughout
                             rollouts, every step is
                             labelled
``hg-dagger``                learner, expert gate      full rank throughout
``drift-dagger``             learner, expert gate      rank modulation: full rank offline,
                                                       r_min from the switch (by default: the
                                                       appendix's FPMO); with a decay, the
                                                       scheduler lowers the rank each offline
                                                       epoch to r_min (the paper's D(RR))
``drift-dagger-lora``        learner, expert gate      full rank offline; LoRA adapters of
                                                       rank r_min injected once at the switch
                                                       (the paper's D(L))
``drift-dagger-lora-sched``  learner, expert gate      LoRA from the start, merged and
                                                       re-injected at every scheduled rank
                                                       change (the paper's D(LR))
``drift-dagger-qr``          learner, expert gate      D(RR), and after every optimizer step
                                                       each factored layer's ``u`` and ``vh``
                                                       re-orthonormalised (the appendix's QR)
``drift-dagger-mplo``        learner, expert gate      rank modulation offline (the scheduler);
                                                       at the switch the layers become plain
                                                       and take LoRA adapters of rank r_min
                                                       (MPLO)
``drift-dagger-dsr``         learner, expert gate      D(RR); online the loss draws its
                                                       diffusion timesteps from the final 10 %
                                                       of the denoising steps only (DSR)
``qlora-dagger``             learner, expert gate      D(LR) with the frozen base stored in
                                                       4 bits (NF4), quantised again at every
                                                       merge (QLoRA; the ``qlora`` extra)
============================ ======================== ========================================

BC grows its dataset like the interactive methods (one expert rollout per iteration), as the
paper's BC baseline does.

``drift-dagger`` departs from the paper by default: bootstrapping at a decaying rank cost
success online at our scales (the learner that bootstrapped at full rank and trains at r_min
online does not), so its default decay is ``"none"``; ``decay="sigmoid"`` (with ``tau=0.5``)
is the paper's D(RR). Its default is the appendix's FPMO (full rank offline, r_min online), so
FPMO has no keyword of its own. The appendix variants default to the paper's sigmoid schedule,
as the paper ran them.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

Adapter = Literal["none", "modulation", "lora", "qlora"]
#: The adapter plans of :mod:`drift_policy.dagger.adapters`, by name.
PlanName = Literal[
    "full-rank",
    "modulated",
    "lora-at-switch",
    "lora-scheduled",
    "reorthonormalized",
    "modulated-then-lora",
    "final-steps-online",
    "qlora-scheduled",
]


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """What one keyword means to the loop."""

    name: str
    gated: bool  # False: the expert drives every online rollout
    plan: PlanName  # what happens to the adapted module (drift_policy.dagger.adapters.PLANS)
    scheduled: bool  # whether the rank scheduler can run during bootstrapping
    # The decay a config without one gets: "none" for drift-dagger (full rank offline, r_min
    # at the switch); the paper's sigmoid for the others (the scheduled ones read it; the rest
    # record it, as every run from before drift-dagger's default changed did).
    default_decay: str = "sigmoid"


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm("bc", gated=False, plan="full-rank", scheduled=False),
        Algorithm("hg-dagger", gated=True, plan="full-rank", scheduled=False),
        Algorithm(
            "drift-dagger", gated=True, plan="modulated", scheduled=True, default_decay="none"
        ),
        Algorithm("drift-dagger-lora", gated=True, plan="lora-at-switch", scheduled=False),
        Algorithm("drift-dagger-lora-sched", gated=True, plan="lora-scheduled", scheduled=True),
        Algorithm("drift-dagger-qr", gated=True, plan="reorthonormalized", scheduled=True),
        Algorithm("drift-dagger-mplo", gated=True, plan="modulated-then-lora", scheduled=True),
        Algorithm("drift-dagger-dsr", gated=True, plan="final-steps-online", scheduled=True),
        Algorithm("qlora-dagger", gated=True, plan="qlora-scheduled", scheduled=True),
    )
}


def get_algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]
