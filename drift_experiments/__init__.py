"""DRIFT-DAgger experiments on the MVS tasks (and robosuite's Lift and Can): the application built
on both libraries.

``drift_envs`` (the environments) and ``drift_policy`` (rank modulation and the DAgger loop)
know nothing of this package; it puts them together the way the paper's experiments do:

- :mod:`~drift_experiments.presets`: :class:`RunConfig` and its presets (configuration
  instances: ``smoke``, ``demo``, ``cpu``, ``cpu-large``, ``cpu-pixels``, ``paper``);
- :mod:`~drift_experiments.settings`: :class:`Settings`, the one settings object from the
  command line (tyro) to the loop, and the run's folder name;
- :mod:`~drift_experiments.experiment`: :func:`run`, a run from its settings to its summary,
  on one process or under torchrun;
- :mod:`~drift_experiments.build`, :mod:`~drift_experiments.demos`,
  :mod:`~drift_experiments.run_folder`, :mod:`~drift_experiments.videos`: the learner, the
  loop's configuration, the demonstration cache, the run folder's life cycle, videos;
- :mod:`~drift_experiments.report`, :mod:`~drift_experiments.paper`,
  :mod:`~drift_experiments.sweep`, :mod:`~drift_experiments.expert`: plots and tables, the
  paper's tables and their sweeps, the expert's row;
- :mod:`~drift_experiments.tasks`: each task's env, expert and names, from drift_envs or, for
  ``lift`` and ``can``, from the robosuite_drift integration (in its own environment);
- :mod:`~drift_experiments.provenance`: the git commit, package versions and processor every
  result records.

    python -m drift_experiments --algo drift-dagger --task pick_place --preset cpu --seed 0

Importing this package (and parsing a command line) imports neither torch nor MuJoCo.
"""

from drift_experiments.presets import PRESETS, RunConfig, preset_for
from drift_experiments.settings import Output, Settings, parse_settings

__all__ = ["PRESETS", "Output", "RunConfig", "Settings", "parse_settings", "preset_for", "run"]


def run(settings: Settings) -> dict:
    """Run, resume or report the experiment of ``settings`` (:func:`experiment.run`)."""
    from drift_experiments.experiment import run as run_experiment

    return run_experiment(settings)
