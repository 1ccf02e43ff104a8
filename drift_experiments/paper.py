"""The paper's tables: their rows (as ``examples/dagger.py`` flags), the paper's own
numbers, our figures from run folders, and the markdown that sets the two side by side.

============== ======================================= ========================================
table          rows                                    columns
============== ======================================= ========================================
decay          HG; D(RR) with the six decays            SR, MBT offline / online / all
rmin           D(RR), r_min = r_max/32 .. r_max/4      SR, MBT (and HG as the ratios' reference)
benchmark      Expert, BC, HG, D(L), D(LR), D(RR),     SR, MSD, NEL, CT
               on pick and place and on microwave
               (robosuite's lift and can: --task)
mbt            HG, D(L), D(LR), D(RR)                  SR, MBT offline / online / all
microwave-rmin the rmin rows on microwave              SR, MBT (and HG as the reference)
appendix       D, QR, FPMO, MPLO, DSR, QLoRA           SR, MBT (ratios to D)
rank-policies  HG; D(RR) with the uniform, relative    SR, CT, MBT offline / online / all
               and energy rank policies                (not in the paper: its Limitations)
============== ======================================= ========================================

The conventions of our figures, stated under every table: SR, NEL, CT and MBT are the mean
and sample standard deviation (ddof 1) over the seeds of a row (one seed: its value alone);
MSD, as in the paper, is the mean and standard deviation of the task duration over
evaluation episodes, here all final-evaluation episodes of all seeds pooled, once over the
successful episodes and once over all of them (a failure counted at the step cap it ran to).
Ratios to HG (the appendix table's: to D) are ratios of means on the same task and preset;
they carry across hardware where absolute times do not. Under every MBT table a
machine-speed check gives each row's first bootstrapping epoch (the same full-rank step in
most rows) and its MBTs relative to it, for rows that ran while the shared machine was faster
or slower. A run without a
``summary.json`` (not started, or not finished) is listed as missing and never averaged in.

This module reads files and writes text only (NumPy, no torch or MuJoCo); which folder holds
which run is the caller's (``examples/reproduce.py``) business.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

TASK_NAMES = {
    "pick_place": "MVS pick and place",
    "microwave": "MVS microwave",
    "lift": "robosuite Lift",
    "can": "robosuite Can",
}
Kind = Literal["mbt", "benchmark", "cost"]
MBT_STAGES = ("offline", "online", "all")


@dataclasses.dataclass(frozen=True)
class Row:
    """One row of a table.

    ``flags`` are the ``examples/dagger.py`` options of its runs (besides preset, task, seed
    and where to write); ``paper`` holds the paper's own numbers per task, written as the
    paper prints them (a task the paper's table has no such row for is absent).
    ``expert``: the scripted expert's row (``examples/expert_eval.py``, not a training run);
    ``reference``: a row the paper's table does not have, run so that ratios to HG exist.
    """

    key: str
    label: str
    flags: tuple[str, ...] = ()
    paper: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    expert: bool = False
    reference: bool = False


@dataclasses.dataclass(frozen=True)
class Table:
    name: str
    title: str  # the paper's table, in words
    kind: Kind
    tasks: tuple[str, ...]
    rows: tuple[Row, ...]
    first_column: str
    paper_setup: str  # the paper's configuration for this table
    base: str = "hg"  # the key of the row the ratio columns divide by
    base_label: str = "HG"  # how the ratio columns name it
    note: str = ""  # what the rows are, where their names alone do not say
    speed_note: str | None = None  # the machine-speed check's note (None: SPEED_NOTE)

    def row(self, key: str) -> Row:
        for row in self.rows:
            if row.key == key:
                return row
        raise KeyError(f"table {self.name!r} has no row {key!r}; its rows: {self.row_keys()}")

    def row_keys(self) -> list[str]:
        return [row.key for row in self.rows]


def _mbt(sr: str, offline: str, online: str, overall: str) -> dict[str, str]:
    return {"sr": sr, "mbt_offline": offline, "mbt_online": online, "mbt_all": overall}


def _bench(sr: str, msd: str, nel: str = "-", ct: str = "-") -> dict[str, str]:
    return {"sr": sr, "msd": msd, "nel": nel, "ct": ct}


HG = ("--algo", "hg-dagger")
DRR = ("--algo", "drift-dagger")
SIGMOID_05 = ("--decay", "sigmoid", "--tau", "0.5")
PNP, MW = "pick_place", "microwave"
LIFT, CAN = "lift", "can"  # robosuite's: run with --task in .venv-robosuite

# The paper's Table "decay functions" (MVS pick and place; MBT in seconds, RTX 4090).
DECAY = Table(
    name="decay",
    title="Decay functions of the rank scheduler (the paper's tab:training_scheduler)",
    kind="mbt",
    tasks=(PNP,),
    first_column="Function",
    paper_setup="100 demonstrations, 100 bootstrapping epochs, 50 online iterations, "
    "r_max 2048, r_min 256",
    rows=(
        Row("hg", "HG", HG, {PNP: _mbt("1.0", "0.27", "0.27", "0.27")}),
        Row("linear", "Linear", (*DRR, "--decay", "linear"),
            {PNP: _mbt("0.96", "0.26", "0.22", "0.25")}),
        Row("cosine", "Cosine", (*DRR, "--decay", "cosine"),
            {PNP: _mbt("1.0", "0.26", "0.22", "0.25")}),
        Row("exp-0.1", "Exp. 0.1", (*DRR, "--decay", "exponential", "--tau", "0.1"),
            {PNP: _mbt("0.88", "0.23", "0.23", "0.23")}),
        Row("exp-0.5", "Exp. 0.5", (*DRR, "--decay", "exponential", "--tau", "0.5"),
            {PNP: _mbt("0.72", "0.22", "0.22", "0.22")}),
        Row("sig-0.1", "Sig. 0.1", (*DRR, "--decay", "sigmoid", "--tau", "0.1"),
            {PNP: _mbt("0.98", "0.25", "0.23", "0.24")}),
        Row("sig-0.5", "Sig. 0.5", (*DRR, *SIGMOID_05),
            {PNP: _mbt("1.0", "0.26", "0.22", "0.24")}),
    ),
)  # fmt: skip

# r_min as fractions of r_max: the paper's 64 .. 512 of 2048.
R_MIN_FRACTIONS = (("r1of32", "1/32", "64"), ("r1of16", "1/16", "128"),
                   ("r1of8", "1/8", "256"), ("r1of4", "1/4", "512"))  # fmt: skip
PAPER_RMIN = {
    PNP: {"64": _mbt("0.78", "0.24", "0.19", "0.22"), "128": _mbt("0.98", "0.25", "0.21", "0.23"),
          "256": _mbt("1.0", "0.26", "0.22", "0.24"), "512": _mbt("1.0", "0.27", "0.24", "0.26")},
    MW: {"64": _mbt("0.78", "0.25", "0.20", "0.21"), "128": _mbt("1.0", "0.25", "0.21", "0.22"),
         "256": _mbt("1.0", "0.26", "0.22", "0.23"), "512": _mbt("1.0", "0.27", "0.25", "0.25")},
}  # fmt: skip
# The paper's rmin tables have no HG row; for pick and place its HG batch times are those of
# the decay table (same task and set-up), for microwave the paper gives none.
PAPER_HG_MBT = {PNP: _mbt("1.0", "0.27", "0.27", "0.27")}


def _rmin_rows(task: str) -> tuple[Row, ...]:
    rows = [
        Row(key, f"r_max{fraction[1:]} (paper {paper})",
            (*DRR, *SIGMOID_05, "--r-min", fraction), {task: PAPER_RMIN[task][paper]})
        for key, fraction, paper in R_MIN_FRACTIONS
    ]  # fmt: skip
    reference = {task: PAPER_HG_MBT[task]} if task in PAPER_HG_MBT else {}
    rows.append(Row("hg", "HG (reference)", HG, reference, reference=True))
    return tuple(rows)


RMIN = Table(
    name="rmin",
    title="Terminal rank r_min (the paper's tab:terminal_ranks)",
    kind="mbt",
    tasks=(PNP,),
    first_column="r_min",
    paper_setup="sigmoid decay, tau 0.5; 100 demonstrations, 100 bootstrapping epochs, "
    "50 online iterations, r_max 2048",
    rows=_rmin_rows(PNP),
)
MICROWAVE_RMIN = Table(
    name="microwave-rmin",
    title="Terminal rank r_min on microwave (the paper's appendix, tab:microwave)",
    kind="mbt",
    tasks=(MW,),
    first_column="r_min",
    paper_setup="sigmoid decay, tau 0.5; 100 demonstrations, 35 bootstrapping epochs, "
    "100 online iterations, r_max 2048",
    rows=_rmin_rows(MW),
)

BENCHMARK = Table(
    name="benchmark",
    title="Benchmark comparison (the paper's tab:sim_scenarios: its two MVS tasks; robosuite's "
    "Lift and Can with --task lift or --task can)",
    kind="benchmark",
    tasks=(PNP, MW),
    first_column="Method",
    paper_setup="pick and place: 100 demonstrations, 100 bootstrapping epochs, 100 online "
    "iterations; microwave: 75, 35, 100; robosuite Lift: 300, 100, 100 (cosine threshold "
    "0.94); Can: 275, 100, 100 (0.95); r_max 2048, r_min 256, sigmoid tau 0.5; "
    "50 evaluation rollouts",
    rows=(
        Row("expert", "Expert", (), {PNP: _bench("0.92", "3.03 ± 0.69"),
                                     MW: _bench("1.00", "3.00 ± 0.29"),
                                     LIFT: _bench("1.00", "0.43 ± 0.03"),
                                     CAN: _bench("0.98", "1.17 ± 0.56")}, expert=True),
        Row("bc", "BC", ("--algo", "bc"), {PNP: _bench("1.00", "2.61 ± 0.23", "4.86", "3.76"),
                                           MW: _bench("1.00", "3.17 ± 0.75", "4.85", "2.66"),
                                           LIFT: _bench("1.00", "0.58 ± 0.61", "1.71", "1.66"),
                                           CAN: _bench("0.90", "1.52 ± 1.19", "4.06", "3.56")}),
        Row("hg", "HG", HG, {PNP: _bench("1.00", "2.54 ± 0.23", "3.26", "3.30"),
                             MW: _bench("1.00", "3.43 ± 0.93", "4.01", "2.41"),
                             LIFT: _bench("0.88", "1.68 ± 1.40", "1.58", "1.62"),
                             CAN: _bench("0.96", "1.20 ± 0.80", "3.15", "3.30")}),
        Row("d-l", "D(L)", ("--algo", "drift-dagger-lora"),
            {PNP: _bench("0.98", "2.60 ± 0.40", "3.14", "3.01"),
             MW: _bench("0.92", "3.37 ± 0.78", "3.60", "2.03"),
             LIFT: _bench("1.00", "0.73 ± 0.61", "1.50", "1.48"),
             CAN: _bench("0.92", "1.33 ± 1.08", "3.25", "3.07")}),
        Row("d-lr", "D(LR)", ("--algo", "drift-dagger-lora-sched"),
            {PNP: _bench("0.58", "3.54 ± 0.84", "3.49", "3.10"),
             MW: _bench("0.34", "4.73 ± 0.42", "4.85", "2.34"),
             LIFT: _bench("0.54", "2.76 ± 2.17", "1.47", "1.47"),
             CAN: _bench("0.44", "3.61 ± 1.58", "3.80", "3.20")}),
        Row("d-rr", "D(RR)", DRR, {PNP: _bench("1.00", "2.73 ± 0.50", "3.21", "2.91"),
                                   MW: _bench("1.00", "3.16 ± 0.60", "3.17", "1.84"),
                                   LIFT: _bench("1.00", "0.50 ± 0.21", "1.46", "1.41"),
                                   CAN: _bench("0.92", "1.42 ± 1.09", "3.34", "2.97")}),
    ),
)  # fmt: skip

MBT = Table(
    name="mbt",
    title="Batch training time (the paper's tab:training_strategies)",
    kind="mbt",
    tasks=(PNP,),
    first_column="Method",
    paper_setup="100 demonstrations, 100 bootstrapping epochs, 50 online iterations, "
    "r_max 2048, r_min 256, sigmoid tau 0.5",
    rows=(
        Row("hg", "HG", HG, {PNP: _mbt("1.0", "0.27", "0.27", "0.27")}),
        Row("d-l", "D(L)", ("--algo", "drift-dagger-lora"),
            {PNP: _mbt("1.0", "0.27", "0.23", "0.26")}),
        Row("d-lr", "D(LR)", ("--algo", "drift-dagger-lora-sched"),
            {PNP: _mbt("0.56", "0.27", "0.23", "0.26")}),
        Row("d-rr", "D(RR)", DRR, {PNP: _mbt("1.0", "0.26", "0.22", "0.24")}),
    ),
)  # fmt: skip

APPENDIX_SPEED_NOTE = (
    "Machine-speed check: epoch 1 is each run's first bootstrapping epoch (mean batch time, "
    "mean ± sample std over seeds), the same full-rank step in D, QR, FPMO, MPLO and DSR "
    "(the sigmoid tau 0.5 schedule starts at r_max, where QR has no factors to "
    "re-orthonormalise); QLoRA starts with LoRA adapters of rank r_max on its NF4 base, "
    "dequantised at every forward, a dearer step. Where epoch 1 differs between rows that "
    "compute the same step, the machine ran at another speed: compare such rows by the MBT "
    "÷ epoch 1 columns."
)

# The paper's appendix table "additional baselines and variants" (MVS pick and place; MBT in
# seconds, RTX 4090). Its D row is D(RR) with the sigmoid decay; FPMO is drift-dagger's
# default here (full rank offline, r_min from the switch), so the two are drift-dagger runs.
APPENDIX = Table(
    name="appendix",
    title="Additional baselines and variants (the paper's appendix, tab:pnp)",
    kind="mbt",
    tasks=(PNP,),
    first_column="Method",
    paper_setup="r_min 256, QLoRA with the sigmoid decay (steepness 0.5); the rest of its "
    "set-up is not stated (its D row has the batch-time table's D(RR) figures: 100 "
    "demonstrations, 100 bootstrapping epochs, 50 online iterations, r_max 2048)",
    rows=(
        Row("d", "D", (*DRR, *SIGMOID_05), {PNP: _mbt("1.0", "0.26", "0.22", "0.24")}),
        Row("qr", "QR", ("--algo", "drift-dagger-qr"),
            {PNP: _mbt("1.0", "0.55", "0.33", "0.47")}),
        Row("fpmo", "FPMO", (*DRR, "--decay", "none"),
            {PNP: _mbt("1.0", "0.28", "0.22", "0.26")}),
        Row("mplo", "MPLO", ("--algo", "drift-dagger-mplo"),
            {PNP: _mbt("1.0", "0.26", "0.22", "0.24")}),
        Row("dsr", "DSR", ("--algo", "drift-dagger-dsr"),
            {PNP: _mbt("0.0", "0.26", "0.22", "0.24")}),
        Row("qlora", "QLoRA", ("--algo", "qlora-dagger"),
            {PNP: _mbt("0.48", "0.27", "0.23", "0.25")}),
    ),
    base="d",
    base_label="D",
    note="D: `drift-dagger --decay sigmoid` (the paper's D(RR)); QR: `drift-dagger-qr` "
    "(D with u and vh re-orthonormalised after every optimizer step); FPMO: `drift-dagger` "
    "with no decay, its default (full rank offline, r_min from the switch); MPLO: "
    "`drift-dagger-mplo` (rank modulation offline, LoRA of rank r_min online); DSR: "
    "`drift-dagger-dsr` (D, online on the final 10 % of the denoising steps only); QLoRA: "
    "`qlora-dagger` (D(LR) on a base stored in NF4). All but FPMO with the sigmoid decay, "
    "tau 0.5.",
    speed_note=APPENDIX_SPEED_NOTE,
)  # fmt: skip

# Not a table of the paper: its Limitations section calls the uniform rank a limitation ("the
# rank adjustment of different convolutional blocks in this work is applied uniformly") and
# per-layer ranks future work. The same D(RR) (drift-dagger's default, full rank offline, r_min
# online) under each rank policy, beside HG, for what the policy does to time and success.
RANK_POLICIES = Table(
    name="rank-policies",
    title="Rank policies: one rank for every layer, or a rank per layer (not in the paper)",
    kind="cost",
    tasks=(PNP,),
    first_column="Rank policy",
    paper_setup="the uniform rank only; its Limitations name per-layer ranks as future work",
    rows=(
        Row("hg", "HG", HG, reference=True),
        Row("uniform", "D(RR) uniform", DRR),
        Row("relative", "D(RR) relative", (*DRR, "--rank-policy", "relative")),
        Row("energy", "D(RR) energy", (*DRR, "--rank-policy", "energy")),
    ),
    note="D(RR): `drift-dagger`, its default (full rank offline, r_min from the switch to "
    "online). Uniform: every layer at min(r_min, its own full rank), the paper's; relative: "
    "every layer at the same fraction r_min / r_max of its own full rank; energy: every "
    "layer at the smallest rank that keeps 0.9 of its spectral energy at r_min "
    '(`--rank-policy`, docs/policy.md, "Per-layer ranks").',
    speed_note="Machine-speed check: epoch 1 is each run's first bootstrapping epoch (mean "
    "batch time, mean ± sample std over seeds), the same full-rank step in every row (D(RR) "
    "bootstraps at full rank whatever its rank policy). Where epoch 1 differs between rows, "
    "the machine ran at another speed: compare such rows by the MBT ÷ epoch 1 columns.",
)

TABLES: dict[str, Table] = {
    t.name: t for t in (DECAY, RMIN, BENCHMARK, MBT, MICROWAVE_RMIN, APPENDIX, RANK_POLICIES)
}


# -- our figures from run folders ----------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunResult:
    """One run of a row (or the expert's evaluation): its files, read, or why it is absent.

    ``status``: "done" (a summary), "incomplete" (started, no summary yet), "missing", or
    "other experiment" (the folder holds a run of other settings, e.g. an older preset).
    """

    seed: int | None
    path: Path
    status: Literal["done", "incomplete", "missing", "other experiment"]
    summary: dict[str, Any] | None = None
    successes: tuple[bool, ...] = ()  # the final evaluation's episodes
    durations: tuple[int, ...] = ()
    epoch1_mbt_s: float | None = None  # mean batch time of the first bootstrapping epoch


def _read_metrics(metrics: Path) -> tuple[dict[str, Any], float | None]:
    """The last record with a final evaluation, and the first offline epoch's batch time."""
    last: dict[str, Any] = {}
    epoch1: float | None = None
    with open(metrics) as f:
        for line in f:
            if line.endswith("\n"):
                record = json.loads(line)
                if record.get("eval_successes") is not None:
                    last = record
                first = record.get("stage") == "offline" and record.get("epoch") == 1
                if first and epoch1 is None and record.get("mbt_s") is not None:
                    epoch1 = float(record["mbt_s"])
    return last, epoch1


def load_run(path: Path, seed: int | None) -> RunResult:
    """The run in ``path`` (a folder of ``examples/dagger.py``)."""
    summary_path = path / "summary.json"
    if not summary_path.is_file():
        status = "incomplete" if (path / "metrics.jsonl").is_file() else "missing"
        return RunResult(seed, path, status)
    summary = json.loads(summary_path.read_text())
    final, epoch1 = _read_metrics(path / "metrics.jsonl")
    return RunResult(
        seed,
        path,
        "done",
        summary,
        tuple(bool(s) for s in final.get("eval_successes", ())),
        tuple(int(d) for d in final.get("eval_durations", ())),
        epoch1,
    )


def load_expert(path: Path) -> RunResult:
    """The expert's evaluation (a JSON file of ``examples/expert_eval.py``)."""
    if not path.is_file():
        return RunResult(None, path, "missing")
    result = json.loads(path.read_text())
    return RunResult(
        None,
        path,
        "done",
        result,
        tuple(bool(s) for s in result["eval_successes"]),
        tuple(int(d) for d in result["eval_durations"]),
    )


@dataclasses.dataclass(frozen=True)
class Spread:
    """Mean and sample standard deviation of some values (None: fewer than two)."""

    n: int
    mean: float | None
    std: float | None

    @classmethod
    def of(cls, values: Sequence[float | None]) -> Spread:
        kept = [float(v) for v in values if v is not None]
        if not kept:
            return cls(0, None, None)
        mean = math.fsum(kept) / len(kept)
        if len(kept) == 1:
            return cls(1, mean, None)
        var = math.fsum((v - mean) ** 2 for v in kept) / (len(kept) - 1)
        return cls(len(kept), mean, math.sqrt(var))

    def cell(self, spec: str, scale: float = 1.0) -> str:
        if self.mean is None:
            return "missing"
        if self.std is None:
            return f"{self.mean * scale:{spec}}"
        return f"{self.mean * scale:{spec}} ± {self.std * scale:{spec}}"


SUMMARY_KEYS = {
    "sr": "final_success_rate",
    "nel": "labels_total",
    "ct": "ct_s",
    "mbt_offline": "mbt_offline_s",
    "mbt_online": "mbt_online_s",
    "mbt_all": "mbt_all_s",
}


@dataclasses.dataclass(frozen=True)
class RowFigures:
    """A row's runs (one per seed, in seed order) and the figures of those that are done."""

    row: Row
    runs: tuple[RunResult, ...]

    @property
    def done(self) -> list[RunResult]:
        return [r for r in self.runs if r.status == "done"]

    def per_seed(self, name: str) -> Spread:
        """Mean and sample std over seeds of one summary figure (``SUMMARY_KEYS``)."""
        key = SUMMARY_KEYS[name]
        return Spread.of([r.summary.get(key) for r in self.done if r.summary is not None])

    def epoch1(self) -> Spread:
        """Mean and sample std over seeds of the first bootstrapping epoch's batch time."""
        return Spread.of([r.epoch1_mbt_s for r in self.done])

    def per_epoch1(self, name: str) -> Spread:
        """Mean and sample std over seeds of one figure divided by the run's own epoch 1."""
        key = SUMMARY_KEYS[name]
        ratios = []
        for r in self.done:
            value = (r.summary or {}).get(key)
            if value is not None and r.epoch1_mbt_s:
                ratios.append(value / r.epoch1_mbt_s)
        return Spread.of(ratios)

    def duration(self, which: Literal["success", "all"]) -> Spread:
        """The task duration over the final-evaluation episodes of every seed, pooled."""
        steps = [
            d
            for r in self.done
            for d, ok in zip(r.durations, r.successes, strict=True)
            if which == "all" or ok
        ]
        return Spread.of(steps)

    def seeds_cell(self) -> str:
        """``3/3``, or how many are done and which seeds are missing or unfinished."""
        if self.row.expert:
            return "-" if self.done else "missing"
        absent = [r for r in self.runs if r.status != "done"]
        cell = f"{len(self.done)}/{len(self.runs)}"
        if absent:
            cell += " (" + ", ".join(f"s{r.seed} {r.status}" for r in absent) + ")"
        return cell


def _ratio(ours: Spread, base: Spread | None) -> str:
    if base is None or ours.mean is None or not base.mean:
        return "-"
    return f"{ours.mean / base.mean:.2f}"


def _paper_ratio(value: str | None, base: str | None) -> str:
    try:
        return f"{float(value) / float(base):.2f}"  # type: ignore[arg-type]
    except (TypeError, ValueError, ZeroDivisionError):
        return "-"


def _paper_with_ratio(value: str | None, base: str | None) -> str:
    if value is None or value == "-":
        return "-"
    ratio = _paper_ratio(value, base)
    return value if ratio == "-" else f"{value} ({ratio})"


def _base(table: Table, figures: Sequence[RowFigures]) -> RowFigures | None:
    """The row the ratio columns divide by (HG, or the table's own), if it has runs."""
    return next((f for f in figures if f.row.key == table.base and f.done), None)


def _paper_base(table: Table, task: str) -> dict[str, str]:
    for row in table.rows:
        if row.key == table.base and task in row.paper:
            return row.paper[task]
    return PAPER_HG_MBT.get(task, {}) if table.base == "hg" else {}


def mbt_table(table: Table, task: str, figures: Sequence[RowFigures]) -> list[str]:
    """Markdown lines: SR and the three mean batch times, ours beside the paper's."""
    header = [table.first_column, "seeds", "SR", "SR (paper)"]
    by = table.base_label
    for stage in MBT_STAGES:
        header += [f"MBT {stage} (ms)", f"÷ {by}", f"paper: s (÷ {by})"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    hg, paper_hg = _base(table, figures), _paper_base(table, task)
    for f in figures:
        paper = f.row.paper.get(task, {})
        cells = [f.row.label, f.seeds_cell(), f.per_seed("sr").cell(".2f"), paper.get("sr", "-")]
        for stage in MBT_STAGES:
            ours = f.per_seed(f"mbt_{stage}")
            base = hg.per_seed(f"mbt_{stage}") if hg is not None else None
            cells += [ours.cell(".1f", 1e3), _ratio(ours, base)]
            cells.append(_paper_with_ratio(paper.get(f"mbt_{stage}"), paper_hg.get(f"mbt_{stage}")))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def speed_table(table: Table, figures: Sequence[RowFigures]) -> list[str]:
    """Markdown lines: each row's first-epoch batch time and its MBTs relative to it.

    The first bootstrapping epoch reads the machine's speed during each run: in HG, D(L) and
    D(RR) (each decay that starts at r_max, every r_min) it is the same full-rank step, so
    rows run at other times can be compared through it when the machine's speed drifted.
    """
    header = [table.first_column, "epoch 1 (ms)", f"÷ {table.base_label}"]
    header += [f"MBT {stage} ÷ epoch 1" for stage in MBT_STAGES]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    hg = _base(table, figures)
    for f in figures:
        if f.row.expert:
            continue
        ours = f.epoch1()
        cells = [f.row.label, ours.cell(".1f", 1e3)]
        cells.append(_ratio(ours, hg.epoch1() if hg is not None else None))
        cells += [f.per_epoch1(f"mbt_{stage}").cell(".2f") for stage in MBT_STAGES]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


SPEED_NOTE = (
    "Machine-speed check: epoch 1 is each run's first bootstrapping epoch (mean batch time, "
    "mean ± sample std over seeds), the same full-rank step in HG, D(L) and D(RR) where its "
    "schedule starts at r_max (sigmoid tau 0.1 starts below it; D(LR) starts with LoRA "
    "adapters of rank r_max, a dearer step). Where epoch 1 differs between rows that "
    "compute the same step, the machine ran at another speed: compare such rows by the MBT "
    "÷ epoch 1 columns (each run's MBT over its own epoch 1), not by the absolute times above."
)


def benchmark_table(table: Table, task: str, figures: Sequence[RowFigures]) -> list[str]:
    """Markdown lines: SR, MSD (two ways), NEL and CT, ours beside the paper's."""
    header = [table.first_column, "seeds", "SR", "SR (paper)", "MSD, successes (×10² steps)"]
    header += ["MSD, all (×10² steps)", "MSD (paper, ×10² steps)", "NEL (×10⁴)"]
    by = table.base_label
    header += ["NEL (paper, ×10⁴)", "CT (s)", f"÷ {by}", f"CT paper: h (÷ {by})"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    hg, paper_hg = _base(table, figures), _paper_base(table, task)
    for f in figures:
        paper = f.row.paper.get(task, {})
        if f.row.expert:
            expert = f.done[0].summary if f.done else None
            sr = Spread.of([expert["final_success_rate"]] if expert else [])
            nel = ct = ct_ratio = "-"
        else:
            sr = f.per_seed("sr")
            nel = f.per_seed("nel").cell(".3f", 1e-4)
            ours_ct = f.per_seed("ct")
            ct = ours_ct.cell(".0f")
            ct_ratio = _ratio(ours_ct, hg.per_seed("ct") if hg is not None else None)
        cells = [f.row.label, f.seeds_cell(), sr.cell(".2f"), paper.get("sr", "-")]
        cells += [f.duration("success").cell(".2f", 1e-2), f.duration("all").cell(".2f", 1e-2)]
        cells += [paper.get("msd", "-"), nel, paper.get("nel", "-"), ct, ct_ratio]
        cells.append(_paper_with_ratio(paper.get("ct"), paper_hg.get("ct")))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def cost_table(table: Table, task: str, figures: Sequence[RowFigures]) -> list[str]:
    """Markdown lines: SR, CT and the three mean batch times, each time with its ratio to the
    base row (a table with no paper numbers: ours only)."""
    by = table.base_label
    header = [table.first_column, "seeds", "SR", "CT (s)", f"÷ {by}"]
    for stage in MBT_STAGES:
        header += [f"MBT {stage} (ms)", f"÷ {by}"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    base = _base(table, figures)
    for f in figures:
        ct = f.per_seed("ct")
        cells = [f.row.label, f.seeds_cell(), f.per_seed("sr").cell(".2f"), ct.cell(".0f")]
        cells.append(_ratio(ct, base.per_seed("ct") if base is not None else None))
        for stage in MBT_STAGES:
            ours = f.per_seed(f"mbt_{stage}")
            cells += [ours.cell(".1f", 1e3)]
            cells.append(_ratio(ours, base.per_seed(f"mbt_{stage}") if base is not None else None))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


_RENDERERS = {"mbt": mbt_table, "benchmark": benchmark_table, "cost": cost_table}


@dataclasses.dataclass(frozen=True)
class Context:
    """What the notes under a table say about how our figures were made."""

    preset: str
    seeds: int
    setup: str  # our configuration, in words (from the preset)


def _split_note(figures: Sequence[RowFigures]) -> str:
    splits, unrecorded = set(), 0
    for f in figures:
        for r in f.done:
            summary = r.summary or {}
            seeds = summary.get("eval_seeds") or []
            split = summary.get("eval_split") or summary.get("settings", {}).get("split")
            if seeds and split:
                splits.add(f"{split} seeds {seeds[0]}-{seeds[-1]} ({len(seeds)} episodes)")
            else:
                unrecorded += 1
    notes = []
    if len(splits) == 1:
        notes.append(f"Evaluation: the {splits.pop()}, at each run's final evaluation.")
    elif splits:
        notes.append("Evaluation (the runs differ!): " + "; ".join(sorted(splits)) + ".")
    if unrecorded:
        notes.append(f"{unrecorded} finished run(s) do not record their evaluation seeds "
                     "(older runs).")  # fmt: skip
    return " ".join(notes) or "Evaluation: no finished run yet."


def _launch_note(figures: Sequence[RowFigures]) -> str:
    launches = [
        launch
        for f in figures
        for r in f.done
        for launch in (r.summary or {}).get("launches", [])
        if launch.get("returncode") == 0
    ]
    if not launches:
        return ""
    jobs = sorted({launch["jobs"] for launch in launches})
    start = [launch["loadavg_start"][0] for launch in launches]
    end = [launch["loadavg_end"][0] for launch in launches]
    return (
        f"How they ran (`examples/reproduce.py`): each run pinned to one core with one torch "
        f"thread, {' or '.join(map(str, jobs))} runs at a time; 1-minute load average "
        f"{min(start):.1f}-{max(start):.1f} when the runs started, "
        f"{min(end):.1f}-{max(end):.1f} when they ended."
    )


def _missing_note(figures: Sequence[RowFigures]) -> str:
    notes = []
    for f in figures:
        absent = [r for r in f.runs if r.status != "done"]
        if f.row.expert and absent:
            notes.append(f"{f.row.label}: {absent[0].status} ({absent[0].path})")
        elif absent:
            seeds = ", ".join(f"s{r.seed} {r.status}" for r in absent)
            where = absent[0].path.parent / f"{absent[0].path.name.rsplit('-s', 1)[0]}-sN"
            notes.append(f"{f.row.label}: {seeds} ({where})")
    if not notes:
        return ""
    return "Missing runs (shown as missing, never averaged in): " + "; ".join(notes) + "."


def conventions(kind: Kind, base: str = "HG") -> str:
    """The notes under a table of ``kind``; ``base``: the row its ratios divide by."""
    common = (
        "Ours: mean ± sample standard deviation (ddof 1) over the seeds of a row, a single "
        "seed its value alone"
    )
    if kind == "cost":
        return (
            f"{common}. CT: cumulative training time (training compute only), in s; MBT: mean "
            "batch training time (optimizer step, EMA) of the offline epochs, of the online "
            "iterations and of all batches, in ms; both on this machine's CPU. "
            f"÷ {base}: the ratio of the mean to {base}'s on the same task and preset."
        )
    if kind == "mbt":
        return (
            f"{common}. MBT: mean batch training time (optimizer step, EMA) of the offline "
            "epochs, of the online iterations and of all batches, ours in ms on this "
            f"machine's CPU, the paper's in s on an RTX 4090. ÷ {base}: the ratio of the mean "
            f"to {base}'s on the same task and preset (the paper's from its own table)."
        )
    return (
        f"{common} (SR, NEL, CT). MSD, as the paper defines it: the mean ± standard deviation "
        "of the task duration (steps, ×10²) over evaluation episodes, here every final-"
        "evaluation episode of every seed pooled, over the successful episodes and over all "
        "of them (a failure counted at the step cap it ran to); the paper does not say which "
        "it reports. NEL: expert labels, offline demonstrations plus online (×10⁴). CT: "
        "cumulative training time (training compute only), ours in s on this machine's CPU, "
        f"the paper's in hours on an RTX 4090; ÷ {base}: the ratio of the mean to {base}'s on "
        "the same task and preset. Expert: the scripted expert on the same evaluation seeds "
        "(one evaluation: no spread over seeds)."
    )


def render(table: Table, figures_by_task: dict[str, Sequence[RowFigures]], context: Context) -> str:
    """The whole markdown document of one table: per task, the table and its notes."""
    out = [f"## {table.title}", ""]
    out.append(
        f"Ours: `{context.preset}` preset ({context.setup}), {context.seeds} seed(s) per row. "
        f"The paper: {table.paper_setup}."
    )
    if table.note:
        out += ["", table.note]
    for task, figures in figures_by_task.items():
        out += ["", f"### {TASK_NAMES.get(task, task)}", ""]
        out += _RENDERERS[table.kind](table, task, figures)
        out += ["", conventions(table.kind, table.base_label), _split_note(figures)]
        out += [note for note in (_launch_note(figures), _missing_note(figures)) if note]
        if table.kind in ("mbt", "cost"):
            out += ["", *speed_table(table, figures), "", table.speed_note or SPEED_NOTE]
    return "\n".join(out) + "\n"
