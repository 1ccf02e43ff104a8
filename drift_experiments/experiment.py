"""A DAgger experiment from its settings to its summary, on one process or under torchrun.

:func:`run` reads top to bottom: check the settings against the loop, start the processes,
open the run folder (a finished run prints its figures, and films them if asked), build the
runner, train (resuming where the folder left off), then videos, plots and the table.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

from drift_experiments import build, report, run_folder
from drift_experiments.provenance import provenance
from drift_experiments.settings import Settings, as_json, parse_settings
from drift_experiments.videos import write_videos

if TYPE_CHECKING:
    from drift_policy.dagger import DaggerConfig, World


def check(settings: Settings, r_max: int | None = None) -> DaggerConfig:
    """Every rule of the run checked before anything starts: the seed bands and the loop's
    own configuration (decay and tau, ranks, gate). Returns that configuration (in paper
    gate mode with a placeholder threshold: the rule needs the demonstrations)."""
    from drift_experiments.tasks import check_settings
    from drift_policy.dagger import seeds

    config = settings.config
    check_settings(settings.task, config.camera)
    seeds.check_disjoint(
        settings.seed, config.online_iterations, config.eval_episodes, config.demo_attempts()
    )
    cos = build.gate_cos(settings, None, None)
    r_max = build.r_max_of(settings) if r_max is None else r_max
    loop = build.dagger_config(settings, r_max, -1.0 if cos is None else cos)
    if loop.r_min > r_max:  # the loop would cap it at r_max: say so instead
        raise ValueError(
            f"r_min={loop.r_min} is above r_max={r_max}, the largest layer rank of the U-Net "
            f"{config.down_dims}"
        )
    return loop


def show_config(settings: Settings) -> dict[str, Any]:
    """The resolved configuration: the settings, the run folder and the loop's DaggerConfig."""
    r_max = build.r_max_of(settings)
    config = check(settings, r_max).to_dict()
    if settings.config.gate_mode == "paper":
        config["gate"]["cos_threshold"] = "paper rule: mean cosine of consecutive demo actions"
    return {
        "variant": settings.variant_name(),
        "run_dir": str(settings.run_folder()),
        "experiment": settings.experiment(),
        "output": as_json(settings.output),
        "r_max": r_max,
        "dagger_config": config,
    }


def start_processes(settings: Settings) -> World:
    """The processes of the run: torchrun's (from its environment variables; the process
    group is initialised here), or this one alone. A batch that does not divide over them
    stops the run before anything starts."""
    from drift_policy.dagger import World

    world = World.from_environment(settings.device)
    try:
        world.shard_size(settings.config.batch_size)
    except ValueError as error:
        world.close()
        raise SystemExit(f"dagger: {error}") from None
    return world


def run(settings: Settings) -> dict[str, Any]:
    """Run (or resume, or report) the experiment; its summary. Settings the loop refuses
    stop it before anything starts (SystemExit with the reason)."""
    settings = build.resolve_device(settings)
    try:
        if settings.output.show_config:
            shown = show_config(settings)
            print(json.dumps(shown, indent=2))
            return shown
        check(settings)
    except ValueError as error:
        raise SystemExit(f"the settings are refused: {error}") from None
    import torch

    if settings.output.threads is not None:
        torch.set_num_threads(settings.output.threads)
    world = start_processes(settings)
    try:
        return _run(settings, world)
    finally:
        world.close()


def _run(settings: Settings, world: World) -> dict[str, Any]:
    run_dir, out = settings.run_folder(), settings.output
    title = f"{settings.algo} on {settings.task} ({settings.obs}, {settings.preset})"
    title += f", run folder {run_dir}" + (f", {world.size} processes" if world.distributed else "")
    try:
        finished = world.broadcast(run_folder.open_run_folder(settings) if world.is_main else None)
    except run_folder.OtherExperimentError as error:
        raise SystemExit(str(error)) from None
    if finished is not None:
        if out.videos > 0:
            _film_finished_run(settings, world)
        if world.is_main:
            report.print_run(finished, title)
        return finished
    runner = build.make_runner(settings, world, provenance=provenance())
    if world.is_main:
        run_folder.write_settings(settings)
    try:
        summary = runner.run()
    finally:
        runner.online.close()  # type: ignore[attr-defined]
        runner.env.close()
    if not world.is_main:
        return summary
    if out.videos > 0:
        write_videos(runner, settings)
    if out.plots:
        report.write_plots(report.group_runs([run_dir]), run_dir / "plots")
        print(f"plots in {run_dir / 'plots'}")
    report.print_run(summary, title)
    return summary


def _film_finished_run(settings: Settings, world: World) -> None:
    """``--videos`` on a finished run: its checkpoint's policy, filmed as at the end of the
    run (nothing trains, and no file of the run changes)."""
    runner = build.make_runner(settings, world)
    try:
        if not runner.restore():
            raise SystemExit(f"{settings.run_folder()} has a summary but no checkpoint to film")
        if world.is_main:
            write_videos(runner, settings)
    finally:
        runner.online.close()  # type: ignore[attr-defined]
        runner.env.close()


DESCRIPTION = (
    "DRIFT-DAgger and its baselines on an MVS task (or robosuite's lift and can, in "
    ".venv-robosuite), headless, resumable."
)


def main(argv: list[str] | None = None, prog: str | None = None) -> dict[str, Any]:
    """The command line (``python -m drift_experiments``, ``examples/dagger.py``)."""
    return run(parse_settings(argv, prog=prog, description=DESCRIPTION))
