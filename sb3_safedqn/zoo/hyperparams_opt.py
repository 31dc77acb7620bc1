"""Optuna sampler for SafeDQN (``-optimize``): rl-zoo3's DQN sampler plus SafeDQN's own parameters.

SafeDQN's parameters, as Optuna sees them (``trial.params``):

- ``safety_threshold_rule``: ``"mean"``, ``"median"``, ``"quantile"``, ``"margin"`` or ``"mean-margin"``
  (the rules the installed library accepts; see :data:`THRESHOLD_RULES`);
- ``safety_threshold_quantile``: q in [0.1, 0.9], for ``"quantile"`` (the spec ``"quantile:q"``);
- ``safety_threshold_margin_percent``: p in [1, 50] (log scale), for the margin rules, as a share of the
  largest safety penalty seen in training (the spec ``"margin:p%"``): a margin free of the reward's scale;
- ``bootstrap``: ``"joint"`` or ``"independent"``;
- ``safe_exploration``: False or True.

A fixed-number threshold is left out: its value depends on each env's reward scale.
"""

from __future__ import annotations

from typing import Any

import optuna
from rl_zoo3.hyperparams_opt import convert_offpolicy_params, sample_dqn_params

from sb3_safedqn.common.safety import ThresholdRule
from sb3_safedqn.safedqn.safedqn import BOOTSTRAPS

#: Every threshold rule the sampler knows, with an example of its spec (to ask the library whether it has it).
THRESHOLD_RULES: dict[str, str] = {
    "mean": "mean",
    "median": "median",
    "quantile": "quantile:0.5",
    "margin": "margin:5%",
    "mean-margin": "mean-margin:5%",
}
QUANTILE_RANGE = (0.1, 0.9)
MARGIN_PERCENT_RANGE = (1.0, 50.0)
#: The names of SafeDQN's own parameters in ``trial.params``.
SAFETY_PARAMS = (
    "safety_threshold_rule",
    "safety_threshold_quantile",
    "safety_threshold_margin_percent",
    "bootstrap",
    "safe_exploration",
)


def available_rules() -> tuple[str, ...]:
    """The rules of :data:`THRESHOLD_RULES` that the installed ``sb3_safedqn`` accepts, in that order.

    The margin rules came with a later version of the library; a study's choices are those of the
    installation that ran it (Optuna refuses a trial whose choices differ within one study).
    """
    rules = []
    for rule, example in THRESHOLD_RULES.items():
        try:
            ThresholdRule(example)
        except ValueError:
            continue
        rules.append(rule)
    return tuple(rules)


def sample_safety_params(trial: optuna.Trial) -> dict[str, Any]:
    """SafeDQN's own parameters for one trial, as raw Optuna parameters (see the module docstring)."""
    params: dict[str, Any] = {"safety_threshold_rule": trial.suggest_categorical("safety_threshold_rule", available_rules())}
    if params["safety_threshold_rule"] == "quantile":
        params["safety_threshold_quantile"] = trial.suggest_float("safety_threshold_quantile", *QUANTILE_RANGE)
    elif params["safety_threshold_rule"] in ("margin", "mean-margin"):
        params["safety_threshold_margin_percent"] = trial.suggest_float(
            "safety_threshold_margin_percent", *MARGIN_PERCENT_RANGE, log=True
        )
    params["bootstrap"] = trial.suggest_categorical("bootstrap", BOOTSTRAPS)
    params["safe_exploration"] = trial.suggest_categorical("safe_exploration", (False, True))
    return params


def convert_safety_params(params: dict[str, Any]) -> dict[str, Any]:
    """SafeDQN's constructor arguments from its raw Optuna parameters.

    :raises ValueError: for an unknown rule, or a rule without its parameter.
    """
    rule = params["safety_threshold_rule"]
    if rule in ("mean", "median"):
        threshold = rule
    elif rule == "quantile":
        threshold = f"quantile:{params['safety_threshold_quantile']:.4g}"
    elif rule in ("margin", "mean-margin"):
        threshold = f"{rule}:{params['safety_threshold_margin_percent']:.4g}%"
    else:
        raise ValueError(f"safety_threshold_rule must be one of {tuple(THRESHOLD_RULES)}, got {rule!r}")
    return {"safety_threshold": threshold, "bootstrap": params["bootstrap"], "safe_exploration": params["safe_exploration"]}


def sample_safedqn_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """rl-zoo3's sampler signature: DQN's hyperparameters (rl-zoo3's sampler) and SafeDQN's own."""
    hyperparams = sample_dqn_params(trial, n_actions, n_envs, additional_args)
    return {**hyperparams, **convert_safety_params(sample_safety_params(trial))}


def convert_safedqn_params(params: dict[str, Any]) -> dict[str, Any]:
    """rl-zoo3's converter signature: a trial's raw parameters (``trial.params``) as SafeDQN's
    arguments, for ``--storage ... --study-name ... --trial-id N`` (training with a trial's values)."""
    dqn = {key: value for key, value in params.items() if key not in SAFETY_PARAMS}
    return {**convert_offpolicy_params(dqn), **convert_safety_params(params)}
