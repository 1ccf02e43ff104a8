"""Why D(LR) does badly: its bootstrapping against HG, D(RR) and D(LR) without re-injection.

The paper blames D(LR)'s failure on merging and re-injecting the LoRA adapters at every rank
change. But D(LR) starts with LoRA at r_max on the *frozen random initial weights*: every
layer computes ``W0 + up @ down`` with ``W0`` the random initialisation, frozen, and ``up``
zero, which is the same function and the same capacity as HG's plain layer, trained through
another parameterisation. This script separates the two causes on the bootstrapping phase,
where they differ most, on the validation seeds (never the reported test seeds):

- HG (``hg-dagger``): plain layers at full rank;
- D(RR) (``drift-dagger``): rank modulation with the preset's schedule;
- D(LR) (``drift-dagger-lora-sched``): LoRA from r_max, merged and re-injected at each rank
  the schedule sets;
- D(LR) without re-injection (``drift-dagger-lora-sched --decay none``): LoRA at r_max for
  every offline epoch (re-injected once, at r_min, only at the switch to online).

Each is a DAgger run with ``--online-iterations 0 --eval-split validation``
(offline bootstrapping, then one evaluation), run as the paper sweeps run them (one
pinned core each, resumable). Then it prints, per variant and seed: the training loss at
chosen epochs, the first epoch trained below r_max (D(LR)'s first re-injection), the success
rate after bootstrapping, and how far training moved the weights: ``||W - W0|| / ||W0||``
(Frobenius) of every Conv1d weight of the U-Net, ``W`` the effective weight after
bootstrapping, ``W0`` the run's initial weight (rebuilt from its seed as the run built it).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from drift_experiments import build, sweep
from drift_experiments.settings import PresetName, parse_settings

VARIANTS = {
    "HG": ["--algo", "hg-dagger"],
    "D(RR)": ["--algo", "drift-dagger"],
    "D(LR)": ["--algo", "drift-dagger-lora-sched"],
    "D(LR), no re-injection": ["--algo", "drift-dagger-lora-sched", "--decay", "none"],
}


@dataclasses.dataclass(frozen=True)
class DlrStudySettings:
    """The study's preset, seeds, parallel runs, reported epochs and folder."""

    preset: PresetName = "cpu"
    """the preset of every run"""
    seeds: int = 2
    """training seeds per variant: 0 .. N-1"""
    jobs: int = 1
    """runs at a time, each pinned to its own core"""
    epochs: str = "1,5,10,15,20,30,40,50"
    """comma-separated offline epochs whose loss is printed"""
    out: str = "runs/dlr"
    """root folder of the runs"""
    report_only: bool = False
    """read the runs that exist, train nothing"""


def command(args: DlrStudySettings, variant: str, seed: int) -> list[str]:
    return [
        *VARIANTS[variant], "--preset", args.preset, "--seed", str(seed),
        "--online-iterations", "0", "--eval-split", "validation", "--out", args.out,
        "--threads", "1", "--videos", "0", "--no-progress", "--no-plots",
    ]  # fmt: skip


def weight_change(run_dir: Path, flags: list[str]) -> list[float]:
    """``||W - W0|| / ||W0||`` per Conv1d of the U-Net, in module order."""
    import torch
    from torch import nn

    from drift_policy.adapted.layer import AdaptedLayer
    from drift_policy.dagger import DaggerConfig, ExpertGate, resume
    from drift_policy.dagger.adapters import Structure, plan_for

    settings = parse_settings(flags)
    env = build.make_env(settings)
    torch.manual_seed(settings.seed)  # as build.make_runner, right before the policy
    initial = build.make_policy(settings, env)
    trained = build.make_policy(settings, env)
    env.close()
    saved = resume.load(run_dir / resume.CHECKPOINT)
    if saved is None:
        raise FileNotFoundError(f"{run_dir} holds no {resume.CHECKPOINT}")
    fields = {**saved["config"], "gate": ExpertGate(**saved["config"]["gate"])}
    config = DaggerConfig(**fields)
    structure = Structure(**saved["state"]["structure"])
    plan_for(config, trained.noise_net).build(trained.noise_net, structure)
    trained.load_state_dict(saved["trainer"]["policy"])
    before = [m.weight for m in initial.noise_net.modules() if isinstance(m, nn.Conv1d)]
    after = [
        m.effective_weight() if isinstance(m, AdaptedLayer) else m.weight
        for m in trained.noise_net.modules()
        if isinstance(m, nn.Conv1d | AdaptedLayer)
    ]
    assert len(before) == len(after), (len(before), len(after))
    with torch.no_grad():
        return [float((a - b).norm() / b.norm()) for a, b in zip(after, before, strict=True)]


def describe(
    args: DlrStudySettings, variant: str, seed: int, folder: Path
) -> dict[str, Any] | None:
    import numpy as np

    if not (folder / "summary.json").is_file():
        return None
    with open(folder / "metrics.jsonl") as f:
        records = [json.loads(line) for line in f]
    offline = [r for r in records if r["stage"] == "offline"]
    top = offline[0]["rank_trained"]
    below = [r["epoch"] for r in offline if r["rank_trained"] < top]
    change = np.array(weight_change(folder, command(args, variant, seed)))
    summary = json.loads((folder / "summary.json").read_text())
    return {
        "loss": {r["epoch"]: r["loss"] for r in offline},
        "first_epoch_below_r_max": below[0] if below else None,
        "success": summary["final_success_rate"],
        "split": summary["eval_split"],
        "change_median": float(np.median(change)),
        "change_min": float(change.min()),
        "change_max": float(change.max()),
        "mbt_offline_ms": 1e3 * summary["mbt_offline_s"],
    }


def dlr_study(args: DlrStudySettings) -> dict[str, list[dict[str, Any] | None]]:
    folders = {
        (variant, seed): parse_settings(command(args, variant, seed)).run_folder()
        for variant in VARIANTS
        for seed in range(args.seeds)
    }
    if not args.report_only:
        jobs = []
        for (variant, seed), folder in folders.items():
            cmd = ["-m", "drift_experiments", *command(args, variant, seed)]
            summary = folder / "summary.json"
            jobs.append(sweep.Job(f"{variant} s{seed}", cmd, folder, summary, summary.is_file))
        sweep.run_jobs(jobs, args.jobs)
    epochs = [int(e) for e in args.epochs.split(",")]
    results: dict[str, list[dict[str, Any] | None]] = {}
    header = ["variant", "seed", *[f"loss @{e}" for e in epochs], "first epoch < r_max"]
    header += ["success (validation)", "weight change median (min-max)", "MBT offline (ms)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for (variant, seed), folder in folders.items():
        found = describe(args, variant, seed, folder)
        results.setdefault(variant, []).append(found)
        if found is None:
            lines.append(f"| {variant} | {seed} | missing ({folder}) |")
            continue
        losses = [f"{found['loss'][e]:.3f}" if e in found["loss"] else "-" for e in epochs]
        change = (
            f"{found['change_median']:.2f} ({found['change_min']:.2f}-{found['change_max']:.2f})"
        )
        cells = [variant, str(seed), *losses, str(found["first_epoch_below_r_max"] or "-")]
        cells += [f"{found['success']:.2f}", change, f"{found['mbt_offline_ms']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    print("\n".join(lines))
    return results
