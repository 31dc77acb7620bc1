"""Safety evaluation for any env: the paper's Table 1 metrics on paired scenarios, with bootstrap
intervals over episodes, a training callback, and cross-seed statistics (rliable).

* :mod:`~sb3_safedqn.evaluation.records`: the outcome keys, per-episode records, the metrics;
* :mod:`~sb3_safedqn.evaluation.protocols`: what evaluation can use beyond SB3's VecEnv API;
* :mod:`~sb3_safedqn.evaluation.runners`: :func:`evaluate_safety` and its one step loop;
* :mod:`~sb3_safedqn.evaluation.statistics`: :func:`summarize`, :func:`cross_seed_statistics`;
* :mod:`~sb3_safedqn.evaluation.callbacks`: :class:`SafetyEvalCallback`.

See docs/evaluation.md.
"""

from __future__ import annotations

import warnings
from typing import Any

from sb3_safedqn.evaluation.callbacks import SafetyEvalCallback
from sb3_safedqn.evaluation.protocols import CleanDecisions, Predictor, Scenario, ScenarioQueue
from sb3_safedqn.evaluation.records import (
    CONFLICT_STEPS_KEY,
    ENV_STEPS_KEY,
    HIGHER_IS_BETTER,
    METRIC_NAMES,
    RATE_NAMES,
    EpisodeRecords,
    OutcomeKeys,
    SafetyMetrics,
)
from sb3_safedqn.evaluation.runners import evaluate_safety
from sb3_safedqn.evaluation.statistics import (
    ALPHA,
    CrossSeedStatistics,
    Estimate,
    Improvement,
    PermutationTest,
    cross_seed_statistics,
    interquartile_mean,
    permutation_test,
    summarize,
)

__all__ = [
    "ALPHA",
    "CONFLICT_STEPS_KEY",
    "ENV_STEPS_KEY",
    "HIGHER_IS_BETTER",
    "METRIC_NAMES",
    "RATE_NAMES",
    "CleanDecisions",
    "CrossSeedStatistics",
    "EpisodeRecords",
    "Estimate",
    "Improvement",
    "OutcomeKeys",
    "PermutationTest",
    "Predictor",
    "SafetyEvalCallback",
    "SafetyMetrics",
    "Scenario",
    "ScenarioQueue",
    "cross_seed_statistics",
    "evaluate_safety",
    "interquartile_mean",
    "permutation_test",
    "summarize",
]


def __getattr__(name: str) -> Any:
    # REQUIRED_INFO_KEYS named the keys every env had to report; they are now the default outcome keys.
    if name == "REQUIRED_INFO_KEYS":
        warnings.warn(
            "REQUIRED_INFO_KEYS is deprecated: evaluate_safety takes its outcome keys as parameters "
            "(collision_key, conflict_key, success_key, each may be None); their defaults are OutcomeKeys()",
            DeprecationWarning,
            stacklevel=2,
        )
        keys = OutcomeKeys()
        return (keys.collision, keys.conflict, keys.success)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
