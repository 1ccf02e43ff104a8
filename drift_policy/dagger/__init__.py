"""DRIFT-DAgger: offline bootstrapping with a rank scheduler, then expert-gated online
adaptation, for any Gymnasium env with an expert and any episode store.

    from drift_policy.dagger import DaggerConfig, DaggerRunner, ExpertGate
    runner = DaggerRunner(DaggerConfig(algo="drift-dagger", ...), policy, env, expert,
                          demos, online_store, {"agent_pos": "agent_pos"}, "runs/x")
    summary = runner.run()

This package does not import drift_envs: the loop needs an env, an expert with ``reset()`` and
``act()``, and stores that follow :mod:`drift_policy.dagger.store`.
"""

from drift_policy.dagger.algorithms import ALGORITHMS, Algorithm, get_algorithm
from drift_policy.dagger.gate import ExpertGate, GateDecision, cosine_similarity
from drift_policy.dagger.loop import DaggerConfig, DaggerRunner
from drift_policy.dagger.metrics import MetricsLog, read_metrics, summarize
from drift_policy.dagger.rollout import EvalResult, RolloutConfig, evaluate, run_rollout
from drift_policy.dagger.store import EpisodeSource, EpisodeStore, RolloutEpisode
from drift_policy.dagger.windows import WindowSampler, valid_window_starts

__all__ = [
    "ALGORITHMS",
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
    "WindowSampler",
    "cosine_similarity",
    "evaluate",
    "get_algorithm",
    "read_metrics",
    "run_rollout",
    "summarize",
    "valid_window_starts",
]
