"""DRIFT-DAgger: offline bootstrapping with a rank scheduler, then expert-gated online
adaptation, for any Gymnasium env with an expert and any episode store.

    from drift_policy.dagger import DaggerConfig, DaggerRunner, ExpertGate
    runner = DaggerRunner(DaggerConfig(algo="drift-dagger", ...), policy, env, expert,
                          demos, online_store, {"agent_pos": "agent_pos"}, "runs/x")
    summary = runner.run()

The modules, from the driver down:

- :mod:`~drift_policy.dagger.loop`: :class:`DaggerRunner`, the two phases and their records;
- :mod:`~drift_policy.dagger.config`: :class:`DaggerConfig`, every field checked;
- :mod:`~drift_policy.dagger.training`: the trainer (optimizer, EMA, scheduler) over
  :mod:`~drift_policy.dagger.adapters` (one plan per kind of adapter) and
  :mod:`~drift_policy.dagger.optimizer` (the optimizer and its parameter order);
- :mod:`~drift_policy.dagger.state` and :mod:`~drift_policy.dagger.resume`: the run's
  counters, checkpoints and the resume protocol;
- :mod:`~drift_policy.dagger.rollout`, :mod:`~drift_policy.dagger.evaluation`,
  :mod:`~drift_policy.dagger.history`, :mod:`~drift_policy.dagger.gate`: acting in the env;
- :mod:`~drift_policy.dagger.world`: the processes of a run (one, or torchrun's);
- :mod:`~drift_policy.dagger.windows`, :mod:`~drift_policy.dagger.store`,
  :mod:`~drift_policy.dagger.metrics`, :mod:`~drift_policy.dagger.seeds`: data and records.

This package does not import drift_envs: the loop needs an env, an expert with ``reset()`` and
``act()``, and stores that follow :mod:`drift_policy.dagger.store`.
"""

try:
    import gymnasium  # noqa: F401
    import tqdm  # noqa: F401
except ImportError as error:
    raise ImportError(
        f"drift_policy.dagger needs {error.name or 'gymnasium and tqdm'}, which the policy extra "
        'installs: pip install "drift-mvs[policy]"'
    ) from error

from drift_policy.dagger.algorithms import ALGORITHMS, Algorithm, get_algorithm
from drift_policy.dagger.config import DaggerConfig
from drift_policy.dagger.evaluation import EvalResult, evaluate, evaluate_waves
from drift_policy.dagger.gate import (
    ExpertGate,
    GateDecision,
    cosine_similarity,
    paper_cos_threshold,
)
from drift_policy.dagger.loop import DaggerRunner
from drift_policy.dagger.metrics import MetricsLog, read_metrics, summarize, task_durations
from drift_policy.dagger.rollout import ActionScale, RolloutConfig, run_rollout
from drift_policy.dagger.state import RunState
from drift_policy.dagger.store import EpisodeSource, EpisodeStore, RolloutEpisode
from drift_policy.dagger.windows import WindowSampler, valid_window_starts
from drift_policy.dagger.world import World

__all__ = [
    "ALGORITHMS",
    "ActionScale",
    "Algorithm",
    "DaggerConfig",
    "DaggerRunner",
    "EpisodeSource",
    "EpisodeStore",
    "EvalResult",
    "ExpertGate",
    "GateDecision",
    "MetricsLog",
    "RolloutConfig",
    "RolloutEpisode",
    "RunState",
    "WindowSampler",
    "World",
    "cosine_similarity",
    "evaluate",
    "evaluate_waves",
    "get_algorithm",
    "paper_cos_threshold",
    "read_metrics",
    "run_rollout",
    "summarize",
    "task_durations",
    "valid_window_starts",
]
