"""Reproduce the paper's experiments: train DQN, SafeDQN, DQN-X and SafeDQN-X, evaluate them on paired
scenarios, attack them, and write Table 1 and the figures (``make reproduce``).

    python -m experiments.paper                       # the default budget: about an hour on 2 CPU cores
    python -m experiments.paper --budget paper        # 1.6 million transitions per model, 3 seeds
    python -m experiments.paper --budget smoke        # a few minutes, to check the pipeline
    python -m experiments.paper --figures-only        # redraw results/figures from the saved results
    python -m experiments.paper --tables-only --include results/paper   # Table 1 of both budgets in results/
    python -m experiments.paper --results results/paper --stages table   # evaluate finished runs only

Resumable: a finished run or evaluation is skipped, an interrupted run continues from its last
checkpoint. Jobs run on a backend: ``--backend local`` (the default), a process pool with one job per
core; ``--backend ray [--address auto|ray://host:port]``, one Ray task per job (docs/scaling.md).
Outputs in ``--results``: table1.json, table1.md, runs/*.json (training curves), routes.json,
attacks.json and figures/*.png (see docs/reproduction.md).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from dataclasses import replace as dataclass_replace
from typing import Any

import numpy as np

from experiments import aggregate, attack_plan, figures, heatmaps
from experiments.cli import add_backend_arguments, backend_from_arguments, parse_stages
from experiments.records import ResultsLayout, read_json, write_json
from experiments.runner import Backend
from experiments.settings import load_settings
from experiments.specs import EvalSpec, ScenarioSet, TrainSpec, evaluation_of, training_spec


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
        # The old script evaluated the paper budget's k-curves every 1.6M // 6 transitions, off the 16-env step grid.
        "paper": Budget("paper", 1_600_000, (0, 1, 2), 200_000, 1_600_000, 200_000, 500),
        "smoke": Budget("smoke", 20_000, (0,), 10_000, 10_000, 2_000, 20),
    }


@dataclass(frozen=True)
class Model:
    """A Table 1 model: an algorithm and what it sees, over the YAML's settings.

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


#: The paper's method: the mean threshold, whatever the library's default rule.
PAPER_RULE = {"safety_threshold": "mean"}
X_ENV = {"n_routes": [3, 25], "observation": "knn", "k_neighbors": 3}
#: The paper's four models: fixed routes with the "global" state, or random 3-25 routes with the k = 3 nearest.
MODELS = {
    "DQN-5": Model("DQN", {"n_routes": 5, "observation": "global"}),
    "DQN-10": Model("DQN", {"n_routes": 10, "observation": "global"}),
    "SafeDQN-5": Model("SafeDQN", {"n_routes": 5, "observation": "global"}, PAPER_RULE),
    "SafeDQN-10": Model("SafeDQN", {"n_routes": 10, "observation": "global"}, PAPER_RULE),
    "DQN-X": Model("DQN", X_ENV),
    "SafeDQN-X": Model("SafeDQN", X_ENV, PAPER_RULE),
}
#: Table 1's rows: (label, model name for a route count).
ROW_MODELS = (("DQN", "DQN-{routes}"), ("SafeDQN", "SafeDQN-{routes}"), ("DQN-X", "DQN-X"), ("SafeDQN-X", "SafeDQN-X"))
TABLE_ROUTES = (5, 10)
K_VALUES = (1, 2, 4, 5)
#: Seeds of the paired scenario sets: validation, Table 1 (by route count), Figure 4. Disjoint from each other.
VALIDATION_BASE_SEED = 300_000
TABLE_BASE_SEEDS = {5: 100_000, 10: 200_000}
ROUTES_BASE_SEED = 500_000
ROUTE_COUNTS = tuple(range(3, 26, 2))


def run_name(model: str, seed: int, k: int | None = None) -> str:
    return f"{model}{'' if k in (None, 3) else f'-k{k}'}-seed{seed}"


def training_specs(budget: Budget, models: Sequence[str] = tuple(MODELS), k_curves: bool = True) -> list[TrainSpec]:
    """Every model on every seed; SafeDQN-X also for k = 1, 2, 4, 5 on the first seed (training curves)."""

    def spec(model: str, seed: int, k: int | None, timesteps: int, eval_every: int) -> TrainSpec:
        definition = MODELS[model]
        env = dict(definition.env_kwargs) if k is None else {**definition.env_kwargs, "k_neighbors": k}
        return training_spec(
            run_name(model, seed, k), definition.algorithm, timesteps, seed,
            validation=ScenarioSet(budget.validation_scenarios, definition.validation_routes, VALIDATION_BASE_SEED),
            eval_every=eval_every, env_kwargs=env, hyperparameters={**definition.hyperparameters, **budget.hyperparameters},
            tags={"model": model, "k": k},
        )  # fmt: skip

    specs = [spec(model, seed, None, budget.timesteps, budget.eval_every) for seed in budget.seeds for model in models]
    if k_curves and "SafeDQN-X" in models:
        specs += [spec("SafeDQN-X", budget.seeds[0], k, budget.k_timesteps, budget.k_eval_every) for k in K_VALUES]
    return specs


def table_specs(budget: Budget, runs: Mapping[str, dict[str, Any]], models: Sequence[str], checkpoint: str) -> list[EvalSpec]:
    """Every model and seed on the same paired scenarios, per-episode records kept for pooling."""
    specs = []
    for model in models:
        for routes in MODELS[model].routes:
            scenarios = ScenarioSet(budget.table_scenarios, routes, TABLE_BASE_SEEDS[routes])
            for seed in budget.seeds:
                record = runs[run_name(model, seed)]
                tags = {"model": model, "routes": routes, "seed": seed}
                specs.append(evaluation_of(record, routes, scenarios, checkpoint=checkpoint, keep_episodes=True, tags=tags))
    return specs


def table_rows(
    evaluations: Sequence[dict[str, Any]], budget: Budget, runs: Mapping[str, dict[str, Any]]
) -> list[dict[str, Any]]:
    """Table 1's rows, in the paper's order, for the models that were evaluated."""
    rows = []
    for routes in TABLE_ROUTES:
        for label, model_name in ROW_MODELS:
            model = model_name.format(routes=routes)
            matching = [e for e in evaluations if e["model"] == model and e["routes"] == routes]
            if matching:
                conflict_penalty = aggregate.conflict_penalty_of(runs[matching[0]["name"]]["env"])
                row = aggregate.pooled_row(label, routes, matching, budget.name, conflict_penalty)
                episodes = [runs[e["name"]].get("training_episodes") for e in matching]
                row["training_episodes"] = float(np.mean(episodes)) if None not in episodes else None
                rows.append(row)
    return rows


def merge_rows(
    kept: Sequence[dict[str, Any]], rows: Sequence[dict[str, Any]], known: Mapping[str, Budget] | None = None
) -> list[dict[str, Any]]:
    """Table 1 with ``rows`` replacing the rows of their budgets and checkpoints in ``kept``, in the paper's order.

    :param known: the budgets rows may have, in the table's order (default: :func:`budgets`, default then paper).
    """
    replaced = {(row["budget"], row.get("checkpoint", "selected")) for row in rows}
    merged = [row for row in kept if (row["budget"], row.get("checkpoint", "selected")) not in replaced] + list(rows)
    order = list(budgets() if known is None else known)
    unknown = sorted({row["budget"] for row in merged} - set(order))
    if unknown:
        raise ValueError(f"Table 1 rows of unknown budgets {unknown}; expected one of {order}")
    labels = [label for label, _ in ROW_MODELS]
    # The paper's row order, each model's budgets side by side.
    return sorted(merged, key=lambda r: (TABLE_ROUTES.index(r["routes"]), labels.index(r["model"]), order.index(r["budget"])))


def write_table_markdown(
    layout: ResultsLayout,
    rows: list[dict[str, Any]],
    runs: Sequence[dict[str, Any]],
    suffix: str = "",
    known: Mapping[str, Budget] | None = None,
) -> None:
    """table1.md from the rows of every budget, with the settings they came from and results/analysis.md appended.

    :param runs: this results folder's run records: the training env's settings, and the mean training episodes of
        rows written before rows kept them.
    :param known: the rows' budgets by name (default: :func:`budgets`).
    """
    from experiments.settings import evaluation_env_kwargs

    known = budgets() if known is None else known

    # This study's main runs: not its k-curve runs, nor another study's variants of its models in the same folder.
    main_runs = [
        r for r in runs
        if r.get("k") in (None, 3) and r.get("training_episodes") is not None and r["name"] == run_name(r["model"], r["seed"])
    ]  # fmt: skip
    env = main_runs[0]["env"] if main_runs else load_settings("safedqn").env_kwargs
    trained, measured = aggregate.conflict_penalty_of(env), aggregate.conflict_penalty_of(evaluation_env_kwargs(env))
    header = [_budget_header(known[budget], [r for r in rows if r["budget"] == budget], main_runs)
              for budget in dict.fromkeys(r["budget"] for r in rows)]  # fmt: skip
    header += [
        "Training settings: `hyperparams/safedqn.yml` (relative positions, progress shaping and the paper-scale conflict",
        f"penalty during training; see docs/reproduction.md). Scores use the env's default reward ({measured:g} per env step",
        f"in conflict); `score*` uses the paper's scale ({trained:g} per env step in conflict).",
    ]
    analysis_path = layout.output("analysis.md")
    analysis = None
    if os.path.exists(analysis_path):
        with open(analysis_path) as f:
            analysis = f.read()
    with open(layout.output(f"table1{suffix}.md"), "w") as f:
        f.write(aggregate.table_markdown(rows, header, analysis, layout.output(f"table1{suffix}.json")))


def _budget_header(budget: Budget, rows: Sequence[dict[str, Any]], main_runs: Sequence[dict[str, Any]]) -> str:
    """One budget's paragraph: its training, checkpoint selection, seeds and scenarios."""
    episodes = [r["training_episodes"] for r in rows if r.get("training_episodes") is not None]
    if not episodes:  # rows written before they kept it: this folder's runs of the budget
        episodes = [r["training_episodes"] for r in main_runs if r.get("timesteps", budget.timesteps) == budget.timesteps]
    mean_episodes = f"mean {np.mean(episodes):,.0f} training episodes" if episodes else "training episodes not recorded"
    selection = (
        f"each evaluated at its checkpoint with the best score on {budget.validation_scenarios} validation scenarios "
        f"(seeds {VALIDATION_BASE_SEED}+)"
        if rows[0].get("checkpoint", "selected") == "selected"
        else "each evaluated at the end of training"
    )
    seeds = sorted({seed for r in rows for seed in r["seeds"]})
    n = budget.table_scenarios
    scenario_seeds = " and ".join(f"{TABLE_BASE_SEEDS[r]}-{TABLE_BASE_SEEDS[r] + n - 1}" for r in TABLE_ROUTES)
    return (
        f"Budget `{budget.name}`: {budget.timesteps:,} training transitions per model ({mean_episodes}), {selection}, "
        f"seeds {seeds}. Every model meets the same {n} scenarios with 5 routes and {n} with 10 (seeds {scenario_seeds}); "
        "rates pool the episodes of all seeds, with 95% bootstrap intervals."
    )


def _by_model(runs: Mapping[str, dict[str, Any]], seed: int) -> dict[str, dict[str, Any]]:
    return {model: runs[run_name(model, seed)] for model in MODELS if run_name(model, seed) in runs}


def reproduce(
    budget: Budget,
    backend: Backend,
    results: str,
    stages: Sequence[str] = ("train", "table", "routes", "attacks", "figures"),
    models: Sequence[str] = tuple(MODELS),
    checkpoint: str = "selected",
    k_curves: bool = True,
) -> None:
    """Run the pipeline's stages in order; each reads what the earlier ones wrote to ``results``."""
    layout = ResultsLayout(results)
    for folder in ("runs", "checkpoints", "figures"):
        os.makedirs(os.path.join(results, folder), exist_ok=True)
    specs = training_specs(budget, models, k_curves)
    if "train" in stages:
        backend.run(specs, results, "training")
    runs = {record["name"]: record for record in layout.run_records()}
    # The evaluations need the main runs; the k-curve runs only feed a figure.
    missing = [spec.name for spec in specs if spec.tags["k"] is None and spec.name not in runs]
    if missing and set(stages) & {"table", "routes", "attacks"}:
        raise FileNotFoundError(f"runs not finished in {results}/runs: {missing}; run the 'train' stage first")
    suffix = "" if checkpoint == "selected" else f".{checkpoint}"
    first = _by_model(runs, budget.seeds[0])

    if "table" in stages:
        evaluations = backend.run(table_specs(budget, runs, models, checkpoint), results, "table 1")
        # Rows of other budgets that --tables-only --include merged in are kept.
        table = layout.output(f"table1{suffix}.json")
        known = {**budgets(), budget.name: budget}
        rows = merge_rows(read_json(table) if os.path.exists(table) else [], table_rows(evaluations, budget, runs), known)
        write_json(table, rows)
        write_table_markdown(layout, rows, list(runs.values()), suffix, known)

    if "routes" in stages and {"DQN-X", "SafeDQN-X"} <= set(models):
        n = budget.attack_scenarios // 2
        specs_routes = [
            evaluation_of(
                first[model],
                routes,
                ScenarioSet(n, routes, ROUTES_BASE_SEED),
                checkpoint=checkpoint,
                tags={"model": model, "routes": routes},
            )  # fmt: skip
            for model in ("DQN-X", "SafeDQN-X")
            for routes in ROUTE_COUNTS
        ]
        write_json(layout.output(f"routes{suffix}.json"), backend.run(specs_routes, results, "route counts"))

    if "attacks" in stages and set(MODELS) <= set(models):
        attacks = backend.run(attack_plan.attack_plan(first, budget.attack_scenarios), results, "attacks")
        probes = [a for a in attacks if a["figure"] == "probe"]
        attacks += backend.run(attack_plan.strategic_plan(first, probes), results, "strategic attacks")
        for attack in attacks:
            attack.pop("preferences", None)
        write_json(layout.output(f"attacks{suffix}.json"), attacks)

    if "figures" in stages and checkpoint == "selected":
        heatmaps.write_heatmap_states(results)
        figures.draw_all(results)


STAGES = ("train", "table", "routes", "attacks", "figures")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.paper", description=__doc__.splitlines()[0])
    parser.add_argument("--budget", choices=sorted(budgets()), default="default")
    parser.add_argument("--results", default="results", help="results folder (default: results)")
    add_backend_arguments(parser)
    parser.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated, from {','.join(STAGES)}")
    parser.add_argument(
        "--models", nargs="+", choices=list(MODELS), default=None,
        help="train only these models (with --stages train: a subset's table would replace the full one)",
    )  # fmt: skip
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="train only these seeds (with --stages train)")
    parser.add_argument(
        "--checkpoint", choices=("selected", "last"), default="selected",
        help="evaluate the best-validation checkpoint (the paper's protocol) or the last; 'last' writes table1.last.json etc.",
    )  # fmt: skip
    parser.add_argument("--figures-only", action="store_true", help="redraw the figures from the saved results")
    parser.add_argument("--tables-only", action="store_true", help="rewrite table1.md from table1.json and analysis.md")
    parser.add_argument(
        "--include", nargs="+", default=[], metavar="DIR",
        help="with --tables-only: merge the Table 1 rows of these results folders (another budget's) into table1.json",
    )  # fmt: skip
    args = parser.parse_args(argv)
    stages = parse_stages(parser, args.stages, STAGES)
    subset = args.models is not None or args.seeds is not None
    if subset and stages != ["train"]:
        parser.error("--models and --seeds pick runs to train: use them with --stages train")
    if args.figures_only:
        figures.draw_all(args.results)
        return
    if args.include and not args.tables_only:
        parser.error("--include merges other results folders' Table 1 rows: use it with --tables-only")
    if args.tables_only:
        layout = ResultsLayout(args.results)
        suffix = "" if args.checkpoint == "selected" else f".{args.checkpoint}"
        rows = read_json(layout.output(f"table1{suffix}.json"))
        for folder in args.include:
            rows = merge_rows(rows, read_json(ResultsLayout(folder).output(f"table1{suffix}.json")))
        if args.include:
            write_json(layout.output(f"table1{suffix}.json"), rows)
        write_table_markdown(layout, rows, layout.run_records(), suffix)
        return
    budget = budgets()[args.budget]
    if args.seeds is not None:
        budget = dataclass_replace(budget, seeds=tuple(args.seeds))
    started = time.time()
    with backend_from_arguments(parser, args) as backend:
        reproduce(budget, backend, args.results, stages, models=args.models or tuple(MODELS), checkpoint=args.checkpoint)
    print(
        f"done in {(time.time() - started) / 60:.1f} min (the jobs: {backend.job_cpu_seconds / 3600:.2f} CPU-hours); "
        f"see {args.results}/table1.md and {args.results}/figures/"
    )


if __name__ == "__main__":
    main()
