"""The paper's figures from DAgger run folders, as PNG (matplotlib, headless).

    python examples/plot_results.py runs/pick_place-state-cpu/* --out runs/plots

Reads each run's ``metrics.jsonl`` (written by ``examples/dagger.py``) and draws, with runs
grouped by algorithm (mean over seeds, one thin line per run):

- ``success_vs_labels.png``: evaluation success rate against expert labels (offline plus
  online) at each evaluation;
- ``batch_time.png``: mean batch training time per stage (offline, online, overall);
- ``loss.png``: training loss per epoch and iteration;
- ``rank.png``: trainable rank of the largest layer over the run (full-rank methods: that
  layer's full rank).

It also prints (and writes as ``comparison.md``) a table per algorithm: final success rate,
expert labels, cumulative training time and mean batch times, as mean and standard deviation
over the runs, with the ratios of the label and time means to those of ``bc`` and
``hg-dagger`` when they are among the runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


@dataclasses.dataclass
class Args:
    run_dirs: list[str]
    out: str = "plots"


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+")
    parser.add_argument("--out", default="plots")
    ns = parser.parse_args(argv)
    return Args(run_dirs=ns.run_dirs, out=ns.out)


def load_run(run_dir: Path) -> list[dict[str, Any]]:
    records = []
    with open(run_dir / "metrics.jsonl") as f:
        for line in f:
            if line.endswith("\n"):
                records.append(json.loads(line))
    if not records:
        raise ValueError(f"{run_dir}/metrics.jsonl holds no record")
    return records


def _step_axis(records: list[dict[str, Any]]) -> np.ndarray:
    """Epochs, then iterations, as one axis of training units."""
    return np.arange(1, len(records) + 1)


def main(args: Args) -> list[Path]:
    runs: dict[str, list[list[dict[str, Any]]]] = defaultdict(list)
    for run_dir in args.run_dirs:
        path = Path(run_dir)
        if not (path / "metrics.jsonl").is_file():
            continue
        records = load_run(path)
        runs[records[-1]["algo"]].append(records)
    if not runs:
        raise ValueError(f"no run folder with a metrics.jsonl among {args.run_dirs}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    colours = {algo: f"C{i}" for i, algo in enumerate(sorted(runs))}
    written = []

    fig, ax = plt.subplots(figsize=(6, 4))
    for algo, group in sorted(runs.items()):
        for records in group:
            evals = [r for r in records if r.get("eval_success_rate") is not None]
            labels = [r["labels_offline"] + r["labels_online"] for r in evals]
            ax.plot(
                labels,
                [r["eval_success_rate"] for r in evals],
                "o-",
                color=colours[algo],
                alpha=0.8,
                label=algo if records is group[0] else None,
            )
    ax.set(xlabel="expert labels (offline + online)", ylabel="success rate", ylim=(-0.02, 1.02))
    ax.set_title("Success rate against expert labels")
    ax.legend()
    written.append(_save(fig, out / "success_vs_labels.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    stages = ("offline", "online", "overall")
    width = 0.8 / len(runs)
    for i, (algo, group) in enumerate(sorted(runs.items())):
        means = [np.mean([_mbt(records, stage) for records in group]) * 1e3 for stage in stages]
        ax.bar(np.arange(3) + i * width, means, width, color=colours[algo], label=algo)
    ax.set_xticks(np.arange(3) + width * (len(runs) - 1) / 2, stages)
    ax.set(ylabel="mean batch training time (ms)")
    ax.set_title("Batch training time per stage")
    ax.legend()
    written.append(_save(fig, out / "batch_time.png"))

    for name, key, ylabel in (("loss.png", "loss", "training loss"), ("rank.png", "rank", "rank")):
        fig, ax = plt.subplots(figsize=(6, 4))
        for algo, group in sorted(runs.items()):
            for records in group:
                values = [r[key] for r in records]
                ax.plot(
                    _step_axis(records),
                    values,
                    color=colours[algo],
                    alpha=0.8,
                    label=algo if records is group[0] else None,
                )
            offline = sum(r["stage"] == "offline" for r in group[0])
            ax.axvline(offline + 0.5, color="grey", lw=0.5)
        ax.set(xlabel="offline epochs, then online iterations", ylabel=ylabel)
        if key == "loss":
            ax.set_yscale("log")
        ax.set_title(f"{ylabel.capitalize()} over the run (line: offline to online)")
        ax.legend()
        written.append(_save(fig, out / name))
    table = comparison_table(runs)
    (out / "comparison.md").write_text(table + "\n")
    print(table)
    return written


def _final(records: list[dict[str, Any]]) -> dict[str, Any]:
    evals = [r for r in records if r.get("eval_success_rate") is not None]
    last = records[-1]
    return {
        "success": evals[-1]["eval_success_rate"] if evals else float("nan"),
        "labels": last["labels_offline"] + last["labels_online"],
        "labels_online": last["labels_online"],
        "ct": last["ct_s"],
        "mbt_offline": _mbt(records, "offline"),
        "mbt_online": _mbt(records, "online"),
        "mbt_overall": _mbt(records, "overall"),
    }


def comparison_table(runs: dict[str, list[list[dict[str, Any]]]]) -> str:
    """Markdown: one row per algorithm, mean +- std over its runs."""
    finals = {algo: [_final(r) for r in group] for algo, group in sorted(runs.items())}
    means = {
        algo: {k: float(np.mean([f[k] for f in rows])) for k in rows[0]}
        for algo, rows in finals.items()
    }

    def cell(algo: str, key: str, scale: float = 1.0, spec: str = ".2f") -> str:
        values = np.array([f[key] for f in finals[algo]]) * scale
        return f"{values.mean():{spec}} +- {values.std():{spec}}"

    def ratio(algo: str, key: str, base: str) -> str:
        return "-" if base not in means else f"{means[algo][key] / means[base][key]:.3f}"

    lines = [
        "| algorithm | runs | final success | expert labels (online) | labels / bc "
        "| CT (s) | CT / hg-dagger | MBT offline (ms) | MBT online (ms) | MBT overall (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for algo in finals:
        lines.append(
            f"| {algo} | {len(finals[algo])} | {cell(algo, 'success')} "
            f"| {cell(algo, 'labels', spec='.0f')} ({cell(algo, 'labels_online', spec='.0f')}) "
            f"| {ratio(algo, 'labels', 'bc')} | {cell(algo, 'ct', spec='.0f')} "
            f"| {ratio(algo, 'ct', 'hg-dagger')} | {cell(algo, 'mbt_offline', 1e3, '.1f')} "
            f"| {cell(algo, 'mbt_online', 1e3, '.1f')} | {cell(algo, 'mbt_overall', 1e3, '.1f')} |"
        )
    return "\n".join(lines)


def _mbt(records: list[dict[str, Any]], stage: str) -> float:
    rows = [r for r in records if stage == "overall" or r["stage"] == stage]
    batches = sum(r["batches"] for r in rows)
    return sum(r["batch_time_sum_s"] for r in rows) / batches if batches else float("nan")


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    for written_path in main(parse_args()):
        print(f"wrote {written_path}")
