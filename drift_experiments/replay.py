"""Online adaptation on recorded data: two learners trained on the same online episodes.

In a DAgger run the learner collects its own data, so two algorithms' online losses compare
different datasets. A replay removes that: the learner bootstraps as its run would (its own
settings, ``online_iterations`` set to 0), then trains after each of a *source* run's online
episodes, in the source's order, exactly as the loop trains after a rollout
(``online_epochs`` passes over demonstrations plus the episodes so far). Whatever differs
between two replays of one source is the learner's training, not its data.

Per iteration it records the training loss and the **prequential loss**: the loss of the
acting policy (the EMA's average) on the expert-labelled windows of the next episode before
training on it, with the diffusion noise fixed by the iteration (so every learner is scored
on the same noise) and averaged over ``noise_draws`` draws. That is how well the learner
predicts the expert on states a learner reached but it has not trained on: the quantity
online adaptation is for. Optionally the final policy is evaluated alone on the evaluation
seeds.

    python -m drift_experiments.replay --source RUN --replay-out DIR [dagger.py flags]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drift_experiments.report import PairedOutcomes
from drift_experiments.settings import Settings, as_json, parse_settings

__all__ = [
    "ReplayComparison",
    "compare",
    "comparison_table",
    "main",
    "pooled_table",
    "prequential_loss",
    "replay",
]


def prequential_loss(
    policy: Any, sampler: Any, seed: int, noise_draws: int, device: Any
) -> float | None:
    """The mean diffusion loss of ``policy`` (in eval mode, no gradient) on every window of
    ``sampler``, with ``noise_draws`` noise draws from a generator seeded by ``seed``; None
    if the sampler holds no window."""
    import torch

    from drift_policy.dagger.actor import to_torch

    if len(sampler) == 0:
        return None
    windows = sampler.gather(np.arange(len(sampler)))
    batch = {
        "obs": to_torch(windows["obs"], device),
        "action": torch.as_tensor(windows["action"]).to(device),
    }
    generator = torch.Generator(device=device).manual_seed(seed)
    was_training = policy.training
    policy.eval()
    try:
        with torch.no_grad():
            losses = [
                float(policy.compute_loss(batch, generator=generator)) for _ in range(noise_draws)
            ]
    finally:
        policy.train(was_training)
    return float(np.mean(losses))


ONLINE_HELP = (
    "how the learner trains online: as-run (as its own run would); reseed:K (new batch and "
    "noise streams, seed K: the A/A control); rank:R (rank-modulated at rank R from the "
    "switch, every layer at min(R, its full rank), moments carried; rank:max-1 puts every "
    "layer one below its full rank); lora:R (LoRA adapters of rank R on the merged weights "
    "from the switch, as drift-dagger-lora)"
)


def parse_online(spec: str) -> tuple[str, int | None]:
    """``"as-run"``, ``"reseed:K"``, ``"rank:R"``, ``"rank:max-1"`` or ``"lora:R"`` as
    (kind, number); ``rank:max-1`` gives number None. A ValueError names a bad spec."""
    kind, _, value = spec.partition(":")
    if kind == "as-run" and not value:
        return kind, None
    if kind == "rank" and value == "max-1":
        return kind, None
    if kind in ("reseed", "rank", "lora") and value.isdigit():
        number = int(value)
        if kind == "reseed" or number >= 1:
            return kind, number
    raise ValueError(f"replay: online must be as-run, reseed:K, rank:R, rank:max-1 or lora:R "
                     f"(R >= 1), got {spec!r}")  # fmt: skip


def change_online(runner: Any, spec: str) -> str:
    """Apply ``spec`` (:func:`parse_online`) to a bootstrapped runner's learner, as the loop's
    switch to online adaptation would; what it did, in words."""
    import drift_policy as dp
    from drift_policy.dagger.adapters import LoRAAtSwitch, Modulated

    kind, number = parse_online(spec)
    trainer = runner.trainer
    module, config = trainer.module, trainer.config
    if kind == "as-run":
        return "as its own run"
    if kind == "reseed":
        trainer.rng = np.random.default_rng([number, 1])
        trainer.train_gen.manual_seed(1_000_000 + number)
        return f"batch and noise streams reseeded with {number}"
    if kind == "rank":
        if not dp.modulated_layers(module):
            dp.modulate(module)
        for _, layer in dp.modulated_layers(module):
            rank = layer.max_rank - 1 if number is None else min(number, layer.max_rank)
            dp.set_rank(layer, max(1, rank), optimizer=trainer.optimizer)
        trainer.plan = Modulated(config, trainer.plan.full_rank)
        ranks = sorted({layer.current_rank for _, layer in dp.modulated_layers(module)})
        return f"rank-modulated, layer ranks {ranks}"
    assert number is not None
    if dp.modulated_layers(module):
        # merged weights: the factors leave the optimizer; the adapters enter it fresh
        dp.demodulate(module)
        trainer.optimizer = _rebuilt(trainer.optimizer, list(trainer.policy.parameters()))
    dp.inject_lora(module, number, alpha=config.lora_alpha, optimizer=trainer.optimizer)
    trainer.plan = LoRAAtSwitch(config, trainer.plan.full_rank)
    return f"LoRA adapters of rank {number} on the merged weights"


def _rebuilt(optimizer: Any, parameters: list[Any]) -> Any:
    """A fresh optimizer of the same class and settings over the module's parameters now,
    keeping the state of those it held before."""
    held = {id(p) for group in optimizer.param_groups for p in group["params"]}
    trainable = [p for p in parameters if p.requires_grad]
    new = type(optimizer)(trainable, **optimizer.defaults)
    for p in trainable:
        if id(p) in held and p in optimizer.state:
            new.state[p] = optimizer.state[p]
    return new


def replay(
    settings: Settings,
    source: Path,
    out: Path,
    noise_draws: int = 4,
    evaluate: bool = False,
    iterations: int | None = None,
    bootstrap_from: Path | None = None,
    online: str = "as-run",
    eval_episodes: int | None = None,
) -> dict[str, Any]:
    """Bootstrap the learner of ``settings`` into ``out/bootstrap`` (or start from a copy of
    ``bootstrap_from``, a finished bootstrap of the same learner), change its online training
    as ``online`` says (:func:`change_online`), then train it on the online episodes of the
    run folder ``source``; writes ``out/replay.jsonl`` (one line per iteration),
    ``out/final.pt`` (the trainer's state) and ``out/summary.json``, and returns the
    summary."""
    import dataclasses

    import torch

    from drift_envs.data import EpisodeDataset
    from drift_experiments import build
    from drift_experiments.experiment import check
    from drift_experiments.provenance import provenance
    from drift_policy.dagger.store import read_episode
    from drift_policy.dagger.windows import WindowSampler
    from drift_policy.dagger.world import World

    parse_online(online)  # refused before anything runs
    store = EpisodeDataset.open(source / "online.zarr")
    total = len(store) if iterations is None else min(iterations, len(store))
    if total == 0:
        raise ValueError(f"replay: the source run {source} holds no online episode")
    online_epochs = settings.config.online_epochs
    boot = dataclasses.replace(
        settings,
        config=dataclasses.replace(settings.config, online_iterations=0),
        output=dataclasses.replace(settings.output, run_dir=str(out / "bootstrap"), videos=0,
                                   plots=False),
    )  # fmt: skip
    settings = build.resolve_device(boot)
    check(settings)
    if settings.output.threads is not None:
        torch.set_num_threads(settings.output.threads)
    out.mkdir(parents=True, exist_ok=True)
    if bootstrap_from is not None and not (out / "bootstrap").exists():
        import shutil

        shutil.copytree(bootstrap_from, out / "bootstrap")
    runner = build.make_runner(settings, World.single(), provenance=provenance())
    bootstrap = runner.run()  # a finished bootstrap is restored, not retrained
    change = change_online(runner, online)
    trainer, sampler = runner.trainer, runner.sampler
    obs_names = runner.obs_names
    acting = trainer.ema.averaged if trainer.ema is not None else trainer.policy
    lines, log = [], out / "replay.jsonl"
    log.write_text("")
    horizons = (runner.policy.obs_horizon, runner.policy.pred_horizon, runner.policy.action_horizon)
    ct = 0.0
    for index in range(total):
        obs, actions, labels = read_episode(store, index, obs_names)
        ahead = WindowSampler(*horizons)
        ahead.add_episode(obs, actions, labels)
        before = prequential_loss(acting, ahead, 1_000_003 * (index + 1), noise_draws,
                                  runner.device)  # fmt: skip
        sampler.add_episode(obs, actions, labels)
        unit = trainer.train(sampler, online_epochs)
        ct += unit.ct_s
        line = {
            "iteration": index + 1,
            "loss": unit.loss,
            "prequential_loss": before,
            "episode_windows": len(ahead),
            "episode_labels": int(labels.sum()),
            "rank": trainer.rank(),
            "trainable": trainer.trainable(),
            "ct_s": ct,
        }
        lines.append(line)
        with log.open("a") as f:
            f.write(json.dumps(line) + "\n")
    summary: dict[str, Any] = {
        "settings": settings.experiment(),
        "source": str(source),
        "iterations": total,
        "noise_draws": noise_draws,
        "online": online,
        "online_change": change,
        "bootstrap_eval_success_rate": _last_eval(runner.run_dir / "metrics.jsonl"),
        "loss_mean": float(np.mean([x["loss"] for x in lines])),
        "prequential_loss_mean": _mean([x["prequential_loss"] for x in lines]),
        "prequential_loss_geomean": _geomean([x["prequential_loss"] for x in lines]),
        "ct_s": ct,
        "provenance": provenance(),
        "bootstrap_ct_s": bootstrap.get("ct_s"),
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    torch.save(trainer.state_dict(), out / "final.pt")
    if evaluate:
        if eval_episodes is not None:
            runner.config = dataclasses.replace(runner.config, eval_episodes=eval_episodes)
        figures = runner.evaluate()
        summary["eval_success_rate"] = figures.get("eval_success_rate")
        summary["eval_successes"] = figures.get("eval_successes")
        summary["eval_seeds"] = figures.get("eval_seeds")
    runner.online.close()  # type: ignore[attr-defined]
    runner.env.close()
    (out / "summary.json").write_text(json.dumps(as_json(summary), indent=2) + "\n")
    return summary


@dataclasses.dataclass(frozen=True)
class ReplayComparison:
    """A replay against a reference replay of the same source: geometric-mean ratios over
    their common iterations (all, and after the first ``late_from``), and their final
    evaluations paired on the evaluation seeds both have (None where they share none)."""

    name: str
    iterations: int
    loss_ratio: float
    prequential_ratio: float
    prequential_ratio_late: float | None
    ct_ratio: float
    paired: PairedOutcomes | None


def _lines(folder: Path) -> list[dict[str, Any]]:
    return [json.loads(t) for t in (folder / "replay.jsonl").read_text().splitlines() if t]


def _ratio(ours: list[dict[str, Any]], base: list[dict[str, Any]], key: str) -> float | None:
    values = [(x[key], y[key]) for x, y in zip(ours, base, strict=False)]
    pairs = [(x, y) for x, y in values if x is not None and y is not None and x > 0 and y > 0]
    return _geomean([x / y for x, y in pairs])


def compare(reference: Path, folder: Path, late_from: int = 10) -> ReplayComparison:
    """``folder``'s replay against ``reference``'s (both of one source: refused otherwise)."""
    ref_summary = json.loads((reference / "summary.json").read_text())
    summary = json.loads((folder / "summary.json").read_text())
    if Path(ref_summary["source"]).resolve() != Path(summary["source"]).resolve():
        raise ValueError(
            f"compare: {folder} replays {summary['source']}, {reference} replays "
            f"{ref_summary['source']}: not the same episodes"
        )
    base, ours = _lines(reference), _lines(folder)
    n = min(len(base), len(ours))
    base, ours = base[:n], ours[:n]
    paired = None
    mine, theirs = (
        dict(zip(x.get("eval_seeds") or [], x.get("eval_successes") or [], strict=True))
        for x in (summary, ref_summary)
    )
    common = sorted(set(mine) & set(theirs))  # the evaluation seeds both were scored on
    if common:
        a, b = [mine[k] for k in common], [theirs[k] for k in common]
        paired = PairedOutcomes(len(common), sum(a), sum(b),
                                sum(x and not y for x, y in zip(a, b, strict=True)),
                                sum(y and not x for x, y in zip(a, b, strict=True)))  # fmt: skip
    loss, preq = _ratio(ours, base, "loss"), _ratio(ours, base, "prequential_loss")
    late = _ratio(ours[late_from:], base[late_from:], "prequential_loss")
    ct = ours[-1]["ct_s"] / base[-1]["ct_s"] if n else float("nan")
    assert loss is not None and preq is not None
    return ReplayComparison(folder.name, n, loss, preq, late, ct, paired)


def comparison_table(reference: Path, folders: list[Path], late_from: int = 10) -> str:
    """A markdown table of :func:`compare` for each of ``folders`` against ``reference``."""
    rows = [
        "| replay | iterations | loss | prequential | prequential, late | CT | success "
        f"(this / {reference.name}) | only this | only {reference.name} | p |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for folder in folders:
        c = compare(reference, folder, late_from)
        late = "-" if c.prequential_ratio_late is None else f"{c.prequential_ratio_late:.3f}"
        if c.paired is None:
            tail = "- | - | - | -"
        else:
            p = c.paired
            tail = (f"{p.a_successes} / {p.b_successes} of {p.pairs} | {p.only_a} | "
                    f"{p.only_b} | {p.p_value:.3f}")  # fmt: skip
        ratios = f"{c.loss_ratio:.3f} | {c.prequential_ratio:.3f} | {late} | {c.ct_ratio:.3f}"
        rows.append(f"| {c.name} | {c.iterations} | {ratios} | {tail} |")
    return "\n".join(rows) + "\n"


def pooled_table(sources: list[Path], reference: str = "hg", late_from: int = 10) -> str:
    """Replays of several sources pooled by name: for each replay name other than
    ``reference`` found in a source folder beside ``reference``, the geometric mean over those
    sources of :func:`compare`'s prequential ratios, and the final evaluations paired per
    source and summed (:class:`PairedOutcomes`), with the exact McNemar test of the sum."""
    found: dict[str, list[ReplayComparison]] = {}
    for source in sources:
        base = source / reference
        if not (base / "summary.json").is_file():
            raise ValueError(f"pooled_table: {source} holds no {reference!r} replay")
        for folder in sorted(p for p in source.iterdir() if (p / "replay.jsonl").is_file()):
            if folder.name != reference:
                found.setdefault(folder.name, []).append(compare(base, folder, late_from))
    rows = [
        f"| replay | sources | prequential | success (this / {reference}) | only this | "
        f"only {reference} | p |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, comparisons in found.items():
        preq = _geomean([c.prequential_ratio for c in comparisons])
        paired = [c.paired for c in comparisons if c.paired is not None]
        if paired:
            total = sum(paired[1:], paired[0])
            tail = (f"{total.a_successes} / {total.b_successes} of {total.pairs} | "
                    f"{total.only_a} | {total.only_b} | {total.p_value:.3f}")  # fmt: skip
        else:
            tail = "- | - | - | -"
        rows.append(
            f"| {name} | {len(comparisons)} ({len(paired)} evaluated) | {preq:.3f} | {tail} |"
        )
    return "\n".join(rows) + "\n"


def _mean(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def _geomean(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None and v > 0]
    return float(math.exp(np.mean(np.log(kept)))) if kept else None


def _last_eval(metrics: Path) -> float | None:
    """The last evaluation's success rate in a metrics file (None without one)."""
    from drift_policy.dagger import read_metrics

    rates = [r["eval_success_rate"] for r in read_metrics(metrics) if "eval_success_rate" in r]
    return rates[-1] if rates else None


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    first = argparse.ArgumentParser(
        prog="python -m drift_experiments.replay", description=__doc__.split("\n\n")[0]
    )
    first.add_argument("--source", type=Path, required=True, help="a finished run folder")
    first.add_argument("--replay-out", type=Path, required=True, help="where to write")
    first.add_argument("--noise-draws", type=int, default=4)
    first.add_argument("--iterations", type=int, default=None)
    first.add_argument("--evaluate", action="store_true", help="evaluate the final policy")
    first.add_argument("--online", default="as-run", help=ONLINE_HELP)
    first.add_argument(
        "--replay-eval-episodes",
        type=int,
        default=None,
        help="episodes of that evaluation (default: the config's)",
    )
    first.add_argument(
        "--bootstrap-from",
        type=Path,
        default=None,
        help="a finished bootstrap folder of the same learner to start from",
    )
    known, rest = first.parse_known_args(argv)
    if known.noise_draws < 1:
        raise SystemExit(f"--noise-draws must be >= 1, got {known.noise_draws}")
    try:
        parse_online(known.online)
    except ValueError as error:
        raise SystemExit(str(error)) from None
    settings = parse_settings(rest, prog="python -m drift_experiments.replay")
    summary = replay(settings, known.source, known.replay_out, known.noise_draws,
                     known.evaluate, known.iterations, known.bootstrap_from,
                     online=known.online, eval_episodes=known.replay_eval_episodes)  # fmt: skip
    shown = {k: v for k, v in summary.items() if not isinstance(v, (list, dict))}
    print(json.dumps(shown, indent=2))
    return summary


if __name__ == "__main__":
    main()
