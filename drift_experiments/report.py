"""Run reports: one run's figures as a table, a comparison of variants, and the paper's
figures from run folders (matplotlib, headless).

Runs are grouped by their full *variant*: task, observations and preset (the run group,
``pick_place-state-cpu``) and the algorithm with every setting that differs from its preset,
as the run's ``settings.json`` records them (the folder name without the seed, e.g.
``drift-dagger-decay=linear``), so two variants are never averaged into one row. A row is
named by its variant alone when all the runs share one group, else ``GROUP/VARIANT``; folders
without ``settings.json`` (older runs) are grouped by algorithm. :func:`write_plots` draws,
per variant (one thin line per run):

- ``success_vs_labels.png``: evaluation success rate against expert labels (offline plus
  online) at each evaluation;
- ``batch_time.png``: mean batch training time per stage (offline, online, overall);
- ``loss.png``: training loss per epoch and iteration;
- ``rank.png``: trainable rank of the largest layer over the run (full-rank methods: that
  layer's full rank).

:func:`comparison_table` has one row per variant: final success rate, task duration (the
paper's MSD) over all episodes (a failure counts at the step cap) and over successful ones,
expert labels, cumulative training time and mean batch times, with the ratios of the label
and time means to those of ``bc`` and ``hg-dagger`` of the same group when they are among the
runs. Spread convention: ``+-`` is the sample standard deviation over the runs (seeds) of a
variant; a variant with a single run shows its value alone.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

SPREAD_NOTE = (
    "Mean +- sample standard deviation over the runs (seeds) of each variant; a variant with "
    "one run shows its value alone. Durations: each run's mean task duration (steps) at its "
    "final evaluation, over all episodes (a failure counts at the step cap) or over the "
    "successful ones only."
)


@dataclasses.dataclass
class Run:
    """One run folder's records and the variant it belongs to: ``group`` is its task,
    observations and preset (``pick_place-state-cpu``; None for older runs without them)."""

    path: Path
    variant: str
    records: list[dict[str, Any]]
    group: str | None = None


def load_run(run_dir: Path) -> Run:
    records = []
    with open(run_dir / "metrics.jsonl") as f:
        for line in f:
            if line.endswith("\n"):
                records.append(json.loads(line))
    if not records:
        raise ValueError(f"{run_dir}/metrics.jsonl holds no record")
    path = run_dir / "settings.json"
    settings = json.loads(path.read_text()) if path.exists() else {}
    experiment = settings.get("experiment") or {}
    group = None
    if all(key in experiment for key in ("task", "obs", "preset")):
        group = f"{experiment['task']}-{experiment['obs']}-{experiment['preset']}"
    return Run(run_dir, settings.get("variant") or records[-1]["algo"], records, group)


def _label(group: str | None, variant: str, groups: set[str | None]) -> str:
    return variant if len(groups) == 1 or group is None else f"{group}/{variant}"


def group_runs(run_dirs: list[str] | list[Path]) -> dict[str, list[Run]]:
    """The runs among ``run_dirs`` (folders with a metrics.jsonl), by full variant (see the
    module docstring for the row names)."""
    runs = [load_run(Path(d)) for d in run_dirs if (Path(d) / "metrics.jsonl").is_file()]
    if not runs:
        raise ValueError(f"no run folder with a metrics.jsonl among {list(run_dirs)}")
    names = {run.group for run in runs}
    groups: dict[str, list[Run]] = {}
    for run in runs:
        groups.setdefault(_label(run.group, run.variant, names), []).append(run)
    return dict(sorted(groups.items()))


def _mbt(records: list[dict[str, Any]], stage: str) -> float | None:
    rows = [r for r in records if stage == "overall" or r["stage"] == stage]
    batches = sum(r["batches"] for r in rows)
    return sum(r["batch_time_sum_s"] for r in rows) / batches if batches else None


def final_figures(run: Run) -> dict[str, float | None]:
    """One run's figures for the table."""
    from drift_policy.dagger.metrics import task_durations

    evals = [r for r in run.records if r.get("eval_success_rate") is not None]
    final = evals[-1] if evals else {}
    msd = task_durations(final.get("eval_durations", []), final.get("eval_successes", []))
    last = run.records[-1]
    return {
        "success": final.get("eval_success_rate"),
        "duration_all": msd.all.mean,
        "duration_success": msd.success.mean,
        "labels": last["labels_offline"] + last["labels_online"],
        "labels_online": last["labels_online"],
        "ct": last["ct_s"],
        "mbt_offline": _mbt(run.records, "offline"),
        "mbt_online": _mbt(run.records, "online"),
        "mbt_overall": _mbt(run.records, "overall"),
    }


def spread(values: list[float | None], spec: str, scale: float = 1.0) -> str:
    """``mean +- sample std`` of the values that are not None (one value: alone)."""
    import numpy as np

    kept = np.array([v for v in values if v is not None], dtype=np.float64) * scale
    if kept.size == 0:
        return "-"
    if kept.size == 1:
        return f"{kept[0]:{spec}}"
    return f"{kept.mean():{spec}} +- {kept.std(ddof=1):{spec}}"


def comparison_table(groups: dict[str, list[Run]]) -> str:
    """Markdown: one row per variant (see the module docstring), then the spread note."""
    import numpy as np

    figures = {variant: [final_figures(run) for run in runs] for variant, runs in groups.items()}
    names = {runs[0].group for runs in groups.values()}

    def base_of(variant: str, algo: str) -> str:
        """The row of ``algo`` in the same group as ``variant``'s runs."""
        return _label(groups[variant][0].group, algo, names)

    def mean(variant: str, key: str) -> float:
        return float(np.mean([f[key] for f in figures[variant] if f[key] is not None]))

    def ratio(variant: str, key: str, algo: str) -> list[str]:
        if not any(base_of(v, algo) in figures for v in figures):
            return []  # no such column
        base = base_of(variant, algo)
        return [f"{mean(variant, key) / mean(base, key):.3f}" if base in figures else "-"]

    has = {algo: any(base_of(v, algo) in figures for v in figures) for algo in ("bc", "hg-dagger")}
    header = ["variant", "runs", "final success", "duration, all (steps)"]
    header += ["duration, successes (steps)", "expert labels", "online labels"]
    header += ["labels / bc"] if has["bc"] else []
    header += ["CT (s)"] + (["CT / hg-dagger"] if has["hg-dagger"] else [])
    header += ["MBT offline (ms)", "MBT online (ms)", "MBT overall (ms)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for variant, rows in figures.items():

        def cell(key: str, spec: str, scale: float = 1.0, rows: list = rows) -> str:
            return spread([r[key] for r in rows], spec, scale)

        cells = [variant, str(len(rows)), cell("success", ".2f"), cell("duration_all", ".1f")]
        cells += [cell("duration_success", ".1f"), cell("labels", ".0f")]
        cells += [cell("labels_online", ".0f"), *ratio(variant, "labels", "bc")]
        cells += [cell("ct", ".0f"), *ratio(variant, "ct", "hg-dagger")]
        cells += [cell(f"mbt_{stage}", ".1f", 1e3) for stage in ("offline", "online", "overall")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join([*lines, "", SPREAD_NOTE])


def print_run(summary: dict[str, Any], title: str) -> None:
    """One run's figures (its ``summary.json``), once, as a key/value table."""

    def fmt(value: Any, spec: str = ".3f", scale: float = 1.0) -> str:
        if value is None:
            return "-"
        return format(value * scale if scale != 1.0 else value, spec)

    def msd(kind: str) -> str:
        mean, std = summary[f"final_duration_{kind}_mean"], summary[f"final_duration_{kind}_std"]
        return f"{fmt(mean, '.1f')} +- {fmt(std, '.1f')}"

    seeds = summary.get("eval_seeds") or []
    split = f"{summary.get('eval_split')} seeds {seeds[0]}-{seeds[-1]}" if seeds else "-"
    rows = [
        ("algorithm", summary["algo"]),
        ("success rate", fmt(summary["final_success_rate"], ".2f")),
        ("episodes evaluated", f"{fmt(summary['final_eval_episodes'], 'd')} ({split})"),
        ("duration, all episodes (steps)", msd("all")),
        ("duration, successes only (steps)", msd("success")),
        ("expert labels offline", fmt(summary["labels_offline"], "d")),
        ("expert labels online", fmt(summary["labels_online"], "d")),
        ("interventions", fmt(summary["interventions"], "d")),
        ("cumulative training time (s)", fmt(summary["ct_s"], ".1f")),
        ("mean batch time offline (ms)", fmt(summary["mbt_offline_s"], ".1f", 1e3)),
        ("mean batch time online (ms)", fmt(summary["mbt_online_s"], ".1f", 1e3)),
        ("mean batch time overall (ms)", fmt(summary["mbt_all_s"], ".1f", 1e3)),
        ("final trainable rank", fmt(summary["final_rank"], "d")),
        ("final trainable parameters", fmt(summary["final_trainable"], "d")),
    ]
    print(f"\n{title}")
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    print(
        "(durations: mean +- sample standard deviation over the evaluation episodes; a failed "
        "episode counts at the step cap in 'all episodes')"
    )


def _success_vs_labels(ax: Any, groups: dict[str, list[Run]], colours: dict[str, str]) -> None:
    for variant, runs in groups.items():
        for run in runs:
            evals = [r for r in run.records if r.get("eval_success_rate") is not None]
            ax.plot(
                [r["labels_offline"] + r["labels_online"] for r in evals],
                [r["eval_success_rate"] for r in evals],
                "o-",
                color=colours[variant],
                alpha=0.8,
                label=variant if run is runs[0] else None,
            )
    ax.set(xlabel="expert labels (offline + online)", ylabel="success rate", ylim=(-0.02, 1.02))
    ax.set_title("Success rate against expert labels")


def _batch_times(ax: Any, groups: dict[str, list[Run]], colours: dict[str, str]) -> None:
    import numpy as np

    stages = ("offline", "online", "overall")
    width = 0.8 / len(groups)
    for i, (variant, runs) in enumerate(groups.items()):
        means = [
            1e3 * float(np.mean([_mbt(run.records, stage) or np.nan for run in runs]))
            for stage in stages
        ]
        ax.bar(np.arange(3) + i * width, means, width, color=colours[variant], label=variant)
    ax.set_xticks(np.arange(3) + width * (len(groups) - 1) / 2, stages)
    ax.set(ylabel="mean batch training time (ms)")
    ax.set_title("Batch training time per stage")


def _over_the_run(
    ax: Any, groups: dict[str, list[Run]], colours: dict[str, str], key: str, ylabel: str
) -> None:
    for variant, runs in groups.items():
        for run in runs:
            ax.plot(
                range(1, len(run.records) + 1),
                [r[key] for r in run.records],
                color=colours[variant],
                alpha=0.8,
                label=variant if run is runs[0] else None,
            )
        offline = sum(r["stage"] == "offline" for r in runs[0].records)
        ax.axvline(offline + 0.5, color="grey", lw=0.5)
    ax.set(xlabel="offline epochs, then online iterations", ylabel=ylabel)
    if key == "loss":
        ax.set_yscale("log")
    ax.set_title(f"{ylabel.capitalize()} over the run (line: offline to online)")


def write_plots(groups: dict[str, list[Run]], out: str | Path) -> list[Path]:
    """The four figures of the module docstring into ``out``; their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    colours = {variant: f"C{i}" for i, variant in enumerate(groups)}
    figures = {
        "success_vs_labels.png": lambda ax: _success_vs_labels(ax, groups, colours),
        "batch_time.png": lambda ax: _batch_times(ax, groups, colours),
        "loss.png": lambda ax: _over_the_run(ax, groups, colours, "loss", "training loss"),
        "rank.png": lambda ax: _over_the_run(ax, groups, colours, "rank", "rank"),
    }
    for name, draw in figures.items():
        fig, ax = plt.subplots(figsize=(6, 4))
        draw(ax)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / name, dpi=120)
        plt.close(fig)
    return [out / name for name in figures]


@dataclasses.dataclass(frozen=True)
class PairedOutcomes:
    """Two variants' final-evaluation outcomes paired by (training seed, evaluation seed)."""

    pairs: int
    a_successes: int
    b_successes: int
    only_a: int  # pairs where a succeeded and b failed
    only_b: int

    def __add__(self, other: PairedOutcomes) -> PairedOutcomes:
        return PairedOutcomes(*(x + y for x, y in zip(
            dataclasses.astuple(self), dataclasses.astuple(other), strict=True)))  # fmt: skip

    @property
    def p_value(self) -> float:
        """Exact two-sided McNemar test: under "neither is better", each discordant pair is a
        fair coin; the probability of a split at least this uneven."""
        m, k = self.only_a + self.only_b, min(self.only_a, self.only_b)
        if m == 0:
            return 1.0
        return min(1.0, 2 * sum(math.comb(m, i) for i in range(k + 1)) / 2**m)


def _final_outcomes(run_dir: Path) -> dict[int, bool]:
    from drift_policy.dagger import read_metrics

    evaluations = [r for r in read_metrics(run_dir / "metrics.jsonl") if "eval_successes" in r]
    if not evaluations:
        raise ValueError(f"{run_dir} has no evaluation in its metrics.jsonl")
    last = evaluations[-1]
    return dict(zip(last["eval_seeds"], last["eval_successes"], strict=True))


def _run_folders(group: str | Path, variant: str) -> dict[str, Path]:
    """Seed -> run folder of ``variant`` in ``group``: one folder, or several joined by
    ``+`` (``NEW+OLD``), where a run in an earlier folder is taken before one of the same
    name in a later folder."""
    found: dict[str, Path] = {}
    for folder in reversed([Path(part) for part in str(group).split("+")]):
        if not folder.is_dir():
            raise FileNotFoundError(f"run group folder {str(folder)!r} does not exist")
        for run in folder.glob(f"{variant}-s*"):
            # "drift-dagger-lora-s*" also matches drift-dagger-lora-sched-s0: keep exact names
            name, _, seed = run.name.rpartition("-s")
            if name == variant and seed.isdigit() and (run / "metrics.jsonl").exists():
                found[seed] = run
    return found


def paired_outcomes(group: str | Path, a: str, b: str) -> PairedOutcomes:
    """Variants ``a`` and ``b`` of a run group (folders ``A-sSEED``, ``B-sSEED``), paired by
    training seed and evaluation seed; seeds only one variant has are left out, and a pair
    of runs evaluated on different seeds is an error.

    ``group`` may join folders with ``+`` (``NEW+OLD``: of two runs of the same name, the
    earlier folder's is used), and may give each variant its own folders, ``A_FOLDERS:
    B_FOLDERS``: a rerun of ``b`` in NEW beside the ``a`` runs it repeated there and the older
    ones it did not is ``NEW+OLD:NEW`` (so no older ``b`` run is mixed in)."""
    folders_a, _, folders_b = str(group).partition(":")
    runs_a, runs_b = _run_folders(folders_a, a), _run_folders(folders_b or folders_a, b)
    total = PairedOutcomes(0, 0, 0, 0, 0)
    for seed in sorted(runs_a.keys() & runs_b.keys(), key=int):
        run_a, run_b = runs_a[seed], runs_b[seed]
        x, y = _final_outcomes(run_a), _final_outcomes(run_b)
        if x.keys() != y.keys():
            raise ValueError(f"{run_a} and {run_b} were evaluated on different seeds")
        total += PairedOutcomes(
            len(x), sum(x.values()), sum(y.values()),
            sum(x[s] and not y[s] for s in x), sum(y[s] and not x[s] for s in x),
        )  # fmt: skip
    return total
