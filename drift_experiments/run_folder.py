"""A run's folder: what it holds, the check that it holds this experiment, and starting over.

``RUN/settings.json`` records the experiment (:meth:`Settings.experiment`); a folder with a
checkpoint of another experiment is never resumed. ``--fresh`` deletes the run's own files,
never the cached demonstrations.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drift_experiments.settings import Settings

SETTINGS = "settings.json"
SUMMARY = "summary.json"
CHECKPOINT = "checkpoint.pt"
RUN_FILES = (CHECKPOINT, "metrics.jsonl", SUMMARY, SETTINGS, "args.json")
RUN_FOLDERS = ("online.zarr", "videos", "plots")


class OtherExperimentError(RuntimeError):
    """The run folder holds a run of another experiment."""


def _flat(document: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in document.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


#: Run settings (:class:`drift_experiments.presets.RunConfig`) added after runs were first
#: recorded, each with the value earlier runs ran with.
ADDED_RUN_SETTINGS: dict[str, Any] = {"camera": "active"}


def read_experiment(run_dir: Path) -> dict[str, Any]:
    """The experiment ``RUN/settings.json`` records, with the settings added since it was
    written at the value the run ran with (:data:`drift_policy.dagger.resume.ADDED_SETTINGS`
    and :data:`ADDED_RUN_SETTINGS`: a run from before the rank policies ran the uniform rank,
    one from before the camera setting an active camera)."""
    from drift_policy.dagger.resume import ADDED_SETTINGS

    experiment = dict(json.loads((run_dir / SETTINGS).read_text())["experiment"])
    config = experiment.get("settings")
    if isinstance(config, dict):
        experiment["settings"] = {**ADDED_SETTINGS, **ADDED_RUN_SETTINGS, **config}
    return experiment


def experiment_changes(saved: dict[str, Any], now: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{setting: (saved, now)}`` for every setting that differs, nested ones dotted."""
    a, b = _flat(saved), _flat(now)
    return {k: (a.get(k), b.get(k)) for k in sorted({*a, *b}) if a.get(k) != b.get(k)}


def check_same_experiment(run_dir: Path, experiment: dict[str, Any]) -> None:
    """Raise :class:`OtherExperimentError` if ``run_dir`` holds a checkpoint of another
    experiment (output options and threads are not part of it)."""
    path = run_dir / SETTINGS
    if not (path.exists() and (run_dir / CHECKPOINT).exists()):
        return
    changed = experiment_changes(read_experiment(run_dir), experiment)
    if changed:
        raise OtherExperimentError(
            f"{run_dir} holds a run of another experiment; (saved, now): {changed}.\n"
            "Use another --run-dir, or --fresh to delete that run and start over."
        )


def clear_run_folder(run_dir: Path) -> list[str]:
    """Delete the run's own files (never the cached demonstrations); what was deleted."""
    deleted = []
    for name in RUN_FILES:
        if (run_dir / name).exists():
            (run_dir / name).unlink()
            deleted.append(name)
    for name in RUN_FOLDERS:
        if (run_dir / name).exists():
            shutil.rmtree(run_dir / name)
            deleted.append(name + "/")
    for stale in run_dir.glob(".checkpoint.pt.*.tmp"):
        stale.unlink()
    return deleted


def open_run_folder(settings: Settings) -> dict[str, Any] | None:
    """``--fresh``, the experiment check, and where the run stands (said aloud): the summary
    of a complete run, None for a run to start or resume."""
    from drift_policy.dagger.resume import read_state

    run_dir = settings.run_folder()
    if settings.output.fresh:
        deleted = clear_run_folder(run_dir)
        print(f"--fresh: deleted {', '.join(deleted) or 'nothing'} in {run_dir}; starting over")
    check_same_experiment(run_dir, settings.experiment())
    state = read_state(run_dir) if run_dir.is_dir() else None
    if state is None:
        print(f"new run in {run_dir}")
    elif state.is_complete(settings.config) and (run_dir / SUMMARY).exists():
        print(
            f"{run_dir} holds a complete run ({state.epochs_done} offline epochs, "
            f"{state.iterations_done} online iterations): nothing to train; its results "
            "follow (--fresh starts it over)."
        )
        return json.loads((run_dir / SUMMARY).read_text())
    return None  # the runner says from where it resumes


def write_settings(settings: Settings) -> None:
    """Record the experiment in the run folder (checked on every resume)."""
    document = {"variant": settings.variant_name(), "experiment": settings.experiment()}
    path = settings.run_folder() / SETTINGS
    path.write_text(json.dumps(document, indent=2) + "\n")
