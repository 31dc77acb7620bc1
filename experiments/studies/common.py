"""What the studies share, defined once: the paper's models and rule, the budgets, the scenario sets,
the attack budgets, run names, and the specs of a cross-seed comparison of finished runs."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from experiments.analysis.robustness import targets_of
from experiments.jobs.records import record_algorithm
from experiments.jobs.settings import load_settings
from experiments.jobs.specs import AttackSpec, EvalSpec, ScenarioSet, TrainSpec, evaluation_of, training_spec
from experiments.studies.study import MissingResults

#: The paper's method: the mean threshold, whatever the library's default rule.
PAPER_RULE = {"safety_threshold": "mean"}
#: The X models' env: random 3-25 routes, the k = 3 nearest intruders.
X_ENV = {"n_routes": [3, 25], "observation": "knn", "k_neighbors": 3}


@dataclass(frozen=True)
class Model:
    """A paper model: an algorithm and what it sees, over the YAML's settings.

    :param algorithm: ``"DQN"`` or ``"SafeDQN"``.
    :param env_kwargs: the training env's route count and observation.
    :param hyperparameters: the model's own hyperparameters over the YAML's.
    """

    algorithm: str
    env_kwargs: dict[str, Any]
    hyperparameters: dict[str, Any] = field(default_factory=dict)

    @property
    def routes(self) -> tuple[int, ...]:
        """Table 1's route counts for this model: its own, or 5 and 10 for the X models."""
        n_routes = self.env_kwargs["n_routes"]
        return TABLE_ROUTES if isinstance(n_routes, (list, tuple)) else (n_routes,)

    @property
    def validation_routes(self) -> int:
        return 10 if isinstance(self.env_kwargs["n_routes"], (list, tuple)) else self.env_kwargs["n_routes"]


#: The paper's four models: fixed routes with the "global" state, or random 3-25 routes with the k = 3 nearest.
MODELS = {
    "DQN-5": Model("DQN", {"n_routes": 5, "observation": "global"}),
    "DQN-10": Model("DQN", {"n_routes": 10, "observation": "global"}),
    "SafeDQN-5": Model("SafeDQN", {"n_routes": 5, "observation": "global"}, PAPER_RULE),
    "SafeDQN-10": Model("SafeDQN", {"n_routes": 10, "observation": "global"}, PAPER_RULE),
    "DQN-X": Model("DQN", X_ENV),
    "SafeDQN-X": Model("SafeDQN", X_ENV, PAPER_RULE),
}
#: The X models, which most studies vary.
X_MODELS = ("DQN-X", "SafeDQN-X")
TABLE_ROUTES = (5, 10)
K_VALUES = (1, 2, 4, 5)

#: Seeds of the paired scenario sets, disjoint from each other: validation (checkpoint selection),
#: Table 1 (by route count; the test scenarios), Figure 4, the attack figures, the strategically-timed
#: attacks' calibration.
VALIDATION_BASE_SEED = 300_000
TABLE_BASE_SEEDS = {5: 100_000, 10: 200_000}
ROUTES_BASE_SEED = 500_000
ATTACK_BASE_SEED = 400_000
#: The test scenarios of the cross-seed studies: 1000 with 10 routes; the first 500 are Table 1's.
TEST_SCENARIOS = ScenarioSet(1000, 10, TABLE_BASE_SEEDS[10])
ATTACK_ROUTES = 10

#: The paper's attack figure's budgets (l-inf, every decision; 0 is clean), and the robustness study's.
FIGURE_EPSILONS = (0.0, 0.01, 0.02, 0.03, 0.05, 0.1)
ROBUSTNESS_EPSILONS = (0.003, 0.01, 0.03)
#: The budget of the strategically-timed attacks and of the attack-frequency figure.
ST_EPSILON = 0.03
#: Steps of seeded episodes whose clean preferences set a strategically-timed attack's beta.
PROBE_STEPS = 60


@dataclass(frozen=True)
class Budget:
    """How much each model trains, and on how many scenarios everything is evaluated.

    :param name: the budget's name (``--budget``).
    :param timesteps: training transitions per model (all envs together).
    :param seeds: the models' seeds.
    :param eval_every: transitions between validation evaluations (and checkpoints).
    :param k_timesteps: training transitions of the SafeDQN-X runs with k = 1, 2, 4, 5 (training curves).
    :param k_eval_every: their evaluation interval.
    :param attack_scenarios: scenarios of each attacked evaluation (half of it for Figure 4).
    :param table_scenarios: Table 1 scenarios per route count.
    :param validation_scenarios: scenarios of the training curves and checkpoint selection.
    :param hyperparameters: overrides of every model's hyperparameters (the tests' tiny buffers).
    """

    name: str
    timesteps: int
    seeds: tuple[int, ...]
    eval_every: int
    k_timesteps: int
    k_eval_every: int
    attack_scenarios: int
    table_scenarios: int = 500
    validation_scenarios: int = 100
    hyperparameters: dict[str, Any] = field(default_factory=dict)


def budgets() -> dict[str, Budget]:
    """The budgets ``--budget`` takes; ``default`` trains for the YAML's ``n_timesteps``."""
    default = load_settings("safedqn").n_timesteps
    return {
        "default": Budget("default", default, (0, 1), 100_000, 300_000, 50_000, 200),
        # The paper budget's k-curves are evaluated every 200,000 transitions too: 1.6M / 6 falls off the 16-env step grid.
        "paper": Budget("paper", 1_600_000, (0, 1, 2), 200_000, 1_600_000, 200_000, 500),
        "smoke": Budget("smoke", 20_000, (0,), 10_000, 10_000, 2_000, 20),
    }


def budget_of(budget: str | Budget, seeds: Sequence[int] | None = None) -> Budget:
    """A budget by name (or as it is), with other seeds if given."""
    chosen = budgets()[budget] if isinstance(budget, str) else budget
    return chosen if seeds is None else dataclasses.replace(chosen, seeds=tuple(seeds))


def run_name(model: str, seed: int, k: int | None = None) -> str:
    """``<model>-seed<n>``; ``<model>-k<k>-seed<n>`` for a k-curve run."""
    return f"{model}{'' if k in (None, 3) else f'-k{k}'}-seed{seed}"


def training_specs(budget: Budget, models: Sequence[str] = tuple(MODELS), k_curves: bool = True) -> list[TrainSpec]:
    """Every model on every seed; SafeDQN-X also for k = 1, 2, 4, 5 on the first seed (training curves)."""

    def spec(model: str, seed: int, k: int | None, timesteps: int, eval_every: int) -> TrainSpec:
        definition = MODELS[model]
        env = dict(definition.env_kwargs) if k is None else {**definition.env_kwargs, "k_neighbors": k}
        return training_spec(
            run_name(model, seed, k),
            definition.algorithm,
            timesteps,
            seed,
            validation=ScenarioSet(budget.validation_scenarios, definition.validation_routes, VALIDATION_BASE_SEED),
            eval_every=eval_every,
            env_kwargs=env,
            hyperparameters={**definition.hyperparameters, **budget.hyperparameters},
            tags={"model": model, "k": k},
        )

    specs = [spec(model, seed, None, budget.timesteps, budget.eval_every) for seed in budget.seeds for model in models]
    if k_curves and "SafeDQN-X" in models:
        specs += [spec("SafeDQN-X", budget.seeds[0], k, budget.k_timesteps, budget.k_eval_every) for k in K_VALUES]
    return specs


def add_budget_argument(parser: argparse.ArgumentParser, default: str, choices: Sequence[str] | None = None) -> None:
    """``--budget NAME``: one of :func:`budgets` (or of ``choices``)."""
    names = list(budgets()) if choices is None else list(choices)
    parser.add_argument("--budget", choices=names, default=default, help=f"the training budget (default: {default})")


def add_reps_argument(parser: argparse.ArgumentParser) -> None:
    """``--reps N``: bootstrap resamples of rliable's cross-seed intervals."""
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples of rliable's cross-seed intervals")


def add_scenarios_argument(parser: argparse.ArgumentParser, default: int = TEST_SCENARIOS.n) -> None:
    """``--scenarios N``: evaluate on the first N of the study's paired test scenarios."""
    parser.add_argument(
        "--scenarios",
        type=int,
        default=default,
        help=f"evaluate on the first N of the paired test scenarios (default: {default}; fewer for a quick look)",
    )


def scenarios_of(args: argparse.Namespace, n_routes: int | None = TEST_SCENARIOS.n_routes) -> ScenarioSet:
    """The study's test scenarios: the first ``args.scenarios`` of :data:`TEST_SCENARIOS` (with ``n_routes`` routes)."""
    return ScenarioSet(args.scenarios, n_routes, TEST_SCENARIOS.base_seed)


def comparison_runs(
    runs: Iterable[Mapping[str, Any]],
    models: Sequence[str],
    seeds: Sequence[int] | None = None,
    run_stems: Mapping[str, str] | None = None,
) -> list[dict[str, Any]]:
    """The finished runs of ``models``: those named ``<stem>-seed<n>`` (not the k-curves or a study's
    variants of a model), each with its ``model``.

    :param runs: the run records, in name order.
    :param models: the model names (the runs' ``model`` field).
    :param seeds: only the runs of these seeds (default: every finished seed).
    :param run_stems: model -> the stem of its runs' names, for a model whose runs another study named
        (default: the model's own name, and its runs' ``model`` field).
    :raises MissingResults: for a model without a finished run.
    """
    stems = {(run_stems or {}).get(model, model): model for model in models}
    found = []
    for record in runs:
        stem = record["name"].rsplit("-seed", 1)[0]
        model = stems.get(stem)
        if model is None or record["name"] != f"{stem}-seed{record['seed']}":
            continue
        if seeds is not None and record["seed"] not in seeds:
            continue
        # A model's own runs carry its name; another study's runs (an alias) carry that study's.
        if model != stem or record["model"] == model:
            found.append({**record, "model": model})
    missing = [model for model in models if not any(record["model"] == model for record in found)]
    if missing:
        raise MissingResults(f"no finished run of {missing} in the results folder's runs/: train them first")
    return found


def comparison_specs(
    runs: Sequence[Mapping[str, Any]],
    models: Sequence[str],
    scenarios: ScenarioSet = TEST_SCENARIOS,
    checkpoints: Sequence[str] = ("selected", "last"),
    attack: AttackSpec | None = None,
    certify_epsilon: float | None = None,
    n_envs: int | None = None,
    options: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[EvalSpec]:
    """Every run of :func:`comparison_runs` at each checkpoint on the same paired scenarios, per-episode
    records kept. Under an ``attack``, every model meets every target it has (DQN only ``"total"``;
    SafeDQN ``"goal"``, ``"safety"`` and ``"total"``): the attack's own ``target`` is ignored, except by
    the adaptive attack (``"violation-pgd"``), whose loss is the decision's: it is evaluated once.

    :param certify_epsilon: also record each evaluation's certified rate at this radius.
    :param n_envs: envs of each evaluation (default: ``EvalSpec``'s).
    :param options: model -> more :class:`~experiments.jobs.specs.EvalSpec` fields of its evaluations
        (``robust_selection``; a ``checkpoint`` there replaces the one of ``checkpoints``).
    """

    def targets(record: Mapping[str, Any]) -> Sequence[AttackSpec | None]:
        if attack is None:
            return [None]
        if attack.perturbation == "violation-pgd":  # its loss is the decision's, whatever the target
            return [attack]
        return [dataclasses.replace(attack, target=name) for name in targets_of(record_algorithm(dict(record)))]

    def tags(record: Mapping[str, Any], target: AttackSpec | None) -> dict[str, Any]:
        return {"model": record["model"], "seed": record["seed"], "target": None if target is None else target.target}

    return [
        evaluation_of(
            dict(record),
            scenarios.n_routes,
            scenarios,
            keep_episodes=True,
            attack=target,
            tags=tags(record, target),
            certify_epsilon=certify_epsilon,
            **({} if n_envs is None else {"n_envs": n_envs}),
            **{"checkpoint": checkpoint, **(options or {}).get(record["model"], {})},
        )
        for record in sorted(runs, key=lambda r: (list(models).index(r["model"]), r["seed"]))
        for checkpoint in checkpoints
        for target in targets(record)
    ]
