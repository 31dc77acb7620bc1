"""Attack planning for the paper's figures: uniform attacks against epsilon and frequency, probes of
each model's clean preferences, then strategically-timed attacks with beta set from those preferences."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from experiments.specs import AttackSpec, EvalSpec, ScenarioSet, evaluation_of

EPSILONS = (0.0, 0.01, 0.02, 0.03, 0.05, 0.1)
FREQUENCIES = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0)
#: Nominal frequencies of the strategically-timed attacks: beta is the (1 - f) quantile of the clean preferences.
ST_FREQUENCIES = (0.05, 0.1, 0.25, 0.5, 0.75)
#: The reference code's beta, run beside the quantile-set ones.
REFERENCE_BETA = 0.005
ST_EPSILON = 0.03
ATTACK_ROUTES = 10
ATTACK_BASE_SEED = 400_000
PROBE_STEPS = 60
#: (model, target) of the strategically-timed attacks: the safety head of SafeDQN, the total Q of DQN.
ST_TARGETS = (
    ("SafeDQN-X", "safety"),
    ("SafeDQN-X", "goal"),
    ("SafeDQN-10", "safety"),
    ("DQN-10", "total"),
    ("DQN-X", "total"),
)


def _attack(record: dict[str, Any], model: str, scenarios: int, attack: AttackSpec, **tags: Any) -> EvalSpec:
    return evaluation_of(
        record, ATTACK_ROUTES, ScenarioSet(scenarios, ATTACK_ROUTES, ATTACK_BASE_SEED), attack=attack,
        probe_steps=PROBE_STEPS if tags.get("figure") == "probe" else 0, tags={"model": model, **tags},
    )  # fmt: skip


def attack_plan(runs: Mapping[str, dict[str, Any]], scenarios: int) -> list[EvalSpec]:
    """Uniform attacks on SafeDQN-10 and SafeDQN-X (goal and safety heads), and the clean probes.

    :param runs: the run record of each attacked model, by model name.
    :param scenarios: scenarios of every attacked evaluation.
    """
    specs = []
    for model in ("SafeDQN-10", "SafeDQN-X"):
        for target in ("goal", "safety"):
            for epsilon in EPSILONS:
                specs.append(_attack(runs[model], model, scenarios, AttackSpec(epsilon, "always", target), figure="epsilon"))
            for frequency in FREQUENCIES:
                attack = AttackSpec(ST_EPSILON, "uniform", target, frequency)
                specs.append(_attack(runs[model], model, scenarios, attack, figure="frequency"))
    for model, target in ST_TARGETS:
        specs.append(_attack(runs[model], model, scenarios, AttackSpec(0.0, "always", target), figure="probe"))
    return specs


def strategic_plan(runs: Mapping[str, dict[str, Any]], probes: list[dict[str, Any]]) -> list[EvalSpec]:
    """Strategically-timed attacks with beta set from each probe's clean preferences, for a spread of
    attack frequencies (preference values depend on each model's Q scale), and the reference beta."""
    specs = []
    for probe in probes:
        preferences = np.asarray(probe["preferences"])
        betas = [(float(np.quantile(preferences, 1 - f)), f) for f in ST_FREQUENCIES] + [(REFERENCE_BETA, None)]
        for beta, frequency in betas:
            attack = AttackSpec(ST_EPSILON, "st", probe["target"], beta)
            specs.append(
                _attack(
                    runs[probe["model"]], probe["model"], probe["scenarios"], attack, figure="st", nominal_frequency=frequency
                )
            )
    return specs
