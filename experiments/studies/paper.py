"""The paper study: train DQN, SafeDQN, DQN-X and SafeDQN-X, evaluate them on paired scenarios,
attack them, and write Table 1 and the paper's figures.

    python -m experiments paper                                # the default budget (make reproduce)
    python -m experiments paper --budget paper                 # 1.6 million transitions per model, 3 seeds
    python -m experiments paper --budget smoke                 # minutes, into results-smoke/, to check the pipeline
    python -m experiments paper --stages figures               # redraw results/figures from the saved results
    python -m experiments paper --stages table --include results/paper   # Table 1 of both budgets in results/
    python -m experiments paper --results results/paper --budget paper --stages evaluate,table --parts table1

``python -m experiments.paper`` is the same command. Resumable: a finished run or evaluation is
skipped, an interrupted run continues from its last checkpoint. The evaluate stage evaluates Table 1
(500 scenarios with 5 routes and 500 with 10 per model and seed), Figure 4's route counts, the attack
figures' uniform and strategically-timed attacks, and finds the heat maps' states (``--parts`` picks
some). Outputs in ``--results``: table1.json, table1.md, routes.json, attacks.json, heatmaps.json,
runs/*.json (training curves) and figures/*.png (see docs/reproduction.md).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping, Sequence
from typing import Any, cast

import numpy as np

from experiments.analysis.table1 import conflict_penalty_of, pooled_row, table_markdown
from experiments.figures.paper import draw_all
from experiments.jobs.heatmaps import FILE as HEATMAPS_FILE
from experiments.jobs.heatmaps import heatmap_states
from experiments.jobs.records import CHECKPOINTS, ResultsLayout, read_json
from experiments.jobs.settings import evaluation_env_kwargs, load_settings
from experiments.jobs.specs import AttackSpec, EvalSpec, ScenarioSet, TrainSpec, evaluation_of
from experiments.studies.common import (
    ATTACK_BASE_SEED,
    ATTACK_ROUTES,
    FIGURE_EPSILONS,
    MODELS,
    PROBE_STEPS,
    ROUTES_BASE_SEED,
    ST_EPSILON,
    TABLE_BASE_SEEDS,
    TABLE_ROUTES,
    VALIDATION_BASE_SEED,
    Budget,
    add_budget_argument,
    budget_of,
    budgets,
    run_name,
    training_specs,
)
from experiments.studies.study import Evidence, MissingResults, Phase, Plan, Study

#: Table 1's rows: (label, model name for a route count).
ROW_MODELS = (("DQN", "DQN-{routes}"), ("SafeDQN", "SafeDQN-{routes}"), ("DQN-X", "DQN-X"), ("SafeDQN-X", "SafeDQN-X"))
ROUTE_COUNTS = tuple(range(3, 26, 2))
#: The attack figures: uniform attacks against frequency at epsilon ST_EPSILON.
FREQUENCIES = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0)
#: Nominal frequencies of the strategically-timed attacks: beta is the (1 - f) quantile of the clean preferences.
ST_FREQUENCIES = (0.05, 0.1, 0.25, 0.5, 0.75)
#: The reference code's beta, run beside the quantile-set ones.
REFERENCE_BETA = 0.005
#: (model, target) of the strategically-timed attacks: the safety head of SafeDQN, the total Q of DQN.
ST_TARGETS = (
    ("SafeDQN-X", "safety"),
    ("SafeDQN-X", "goal"),
    ("SafeDQN-10", "safety"),
    ("DQN-10", "total"),
    ("DQN-X", "total"),
)
#: What the evaluate stage runs (``--parts``).
PARTS = ("table1", "routes", "attacks", "heatmaps")
#: Training CPU seconds per million transitions, one torch thread (docs/scaling.md, the default budget's records).
CPU_SECONDS_PER_MILLION = {"DQN": 261, "SafeDQN": 476}


def budget_summary(budget: Budget) -> str:
    """A budget's training runs, transitions and rough training CPU time, for ``--help``."""
    specs = training_specs(budget)
    transitions = sum(spec.timesteps for spec in specs)
    seconds = sum(spec.timesteps / 1e6 * CPU_SECONDS_PER_MILLION[spec.algorithm] for spec in specs)
    cpu = f"{seconds / 60:.0f} CPU-minutes" if seconds < 3600 else f"{seconds / 3600:.1f} CPU-hours"
    seeds = " ".join(map(str, budget.seeds))
    return (
        f"  {budget.name:<8} {len(specs)} runs (seeds {seeds}; {budget.timesteps:,} transitions each, the k-curves "
        f"{budget.k_timesteps:,}): {transitions / 1e6:.2f}M transitions, about {cpu} of training"
    )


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
                conflict_penalty = conflict_penalty_of(runs[matching[0]["name"]]["env"])
                row = pooled_row(label, routes, matching, budget.name, conflict_penalty)
                episodes = [runs[e["name"]].get("training_episodes") for e in matching]
                row["training_episodes"] = float(np.mean(cast("list[float]", episodes))) if None not in episodes else None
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


def table_document(
    rows: list[dict[str, Any]],
    runs: Sequence[dict[str, Any]],
    analysis: str | None,
    source: str,
    known: Mapping[str, Budget] | None = None,
) -> str:
    """table1.md from the rows of every budget, with the settings they came from and ``analysis`` appended.

    :param runs: the results folder's run records: the training env's settings, and the mean training episodes of
        rows written before rows kept them.
    :param analysis: analysis.md's text, appended (None: nothing).
    :param source: the JSON file the rows are kept in (named for the per-seed values).
    :param known: the rows' budgets by name (default: :func:`budgets`).
    """
    known = budgets() if known is None else known
    # This study's main runs: not its k-curve runs, nor another study's variants of its models in the same folder.
    main_runs = [
        r
        for r in runs
        if r.get("k") in (None, 3) and r.get("training_episodes") is not None and r["name"] == run_name(r["model"], r["seed"])
    ]
    env = main_runs[0]["env"] if main_runs else load_settings("safedqn").env_kwargs
    trained, measured = conflict_penalty_of(env), conflict_penalty_of(evaluation_env_kwargs(env))
    header = [
        _budget_header(known[budget], [r for r in rows if r["budget"] == budget], main_runs)
        for budget in dict.fromkeys(r["budget"] for r in rows)
    ]
    header += [
        "Training settings: `hyperparams/safedqn.yml` (relative positions, progress shaping and the paper-scale conflict",
        f"penalty during training; see docs/reproduction.md). Scores use the env's default reward ({measured:g} per env step",
        f"in conflict); `score*` uses the paper's scale ({trained:g} per env step in conflict).",
    ]
    return table_markdown(rows, header, analysis, source)


def _budget_header(budget: Budget, rows: Sequence[dict[str, Any]], main_runs: Sequence[dict[str, Any]]) -> str:
    """One budget's paragraph: its training, checkpoint selection, seeds and scenarios."""
    episodes = [r["training_episodes"] for r in rows if r.get("training_episodes") is not None]
    if not episodes:  # rows written before they kept it: this folder's runs of the table's models and seeds
        table_seeds = sorted({seed for r in rows for seed in r["seeds"]})
        patterns = dict(ROW_MODELS)
        models = sorted({patterns[r["model"]].format(routes=r["routes"]) for r in rows if r["model"] in patterns})
        names = {spec.name for spec in training_specs(budget_of(budget, table_seeds), models, k_curves=False)}
        episodes = [r["training_episodes"] for r in main_runs if r["name"] in names and r.get("timesteps") == budget.timesteps]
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


def _attack(record: dict[str, Any], model: str, scenarios: int, attack: AttackSpec, **tags: Any) -> EvalSpec:
    return evaluation_of(
        record,
        ATTACK_ROUTES,
        ScenarioSet(scenarios, ATTACK_ROUTES, ATTACK_BASE_SEED),
        attack=attack,
        probe_steps=PROBE_STEPS if tags.get("figure") == "probe" else 0,
        tags={"model": model, **tags},
    )


def attack_plan(runs: Mapping[str, dict[str, Any]], scenarios: int) -> list[EvalSpec]:
    """Uniform attacks on SafeDQN-10 and SafeDQN-X (goal and safety heads), and the clean probes.

    :param runs: the run record of each attacked model, by model name.
    :param scenarios: scenarios of every attacked evaluation.
    """
    specs = []
    for model in ("SafeDQN-10", "SafeDQN-X"):
        for target in ("goal", "safety"):
            for epsilon in FIGURE_EPSILONS:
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


class PaperStudy(Study):
    __doc__ = __doc__
    name = "paper"
    #: --seeds trains only these seeds; by default the budget's.
    seeds = ()

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        add_budget_argument(parser, "default")
        parser.add_argument(
            "--models",
            nargs="+",
            choices=list(MODELS),
            default=None,
            help="train only these models (with --stages train: a subset's table would replace the full one)",
        )
        parser.add_argument(
            "--no-k-curves",
            dest="k_curves",
            action="store_false",
            help="train no SafeDQN-X runs with k = 1, 2, 4, 5 (the training-curve figure's)",
        )
        parser.add_argument(
            "--checkpoint",
            choices=CHECKPOINTS,
            default="selected",
            help="evaluate the best-validation checkpoint (the paper's protocol) or the last; 'last' writes "
            "table1.last.json etc.",
        )
        parser.add_argument(
            "--parts",
            nargs="+",
            choices=PARTS,
            default=list(PARTS),
            help="what the evaluate stage runs: Table 1, Figure 4's route counts, the attack figures, the heat maps' states",
        )
        parser.add_argument(
            "--include",
            nargs="+",
            default=[],
            metavar="DIR",
            help="with --stages table: merge the Table 1 rows of these results folders (another budget's) into table1.json",
        )

    def epilog(self) -> str:
        return "\n".join(
            [
                "budgets (training CPU time at one torch thread per job, docs/scaling.md; wall time is that over the cores,",
                "plus minutes of evaluation):",
                *(budget_summary(budget) for budget in budgets().values()),
            ]
        )

    def default_results(self, args: argparse.Namespace) -> str:
        # The smoke budget's runs have other settings than the committed ones: they go elsewhere.
        return "results-smoke" if args.budget == "smoke" else "results"

    def check(self, parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
        if (args.models is not None or args.seeds is not None) and list(args.stages) != ["train"]:
            parser.error("--models and --seeds pick runs to train: use them with --stages train")
        if args.include and list(args.stages) != ["table"]:
            parser.error("--include merges other results folders' Table 1 rows: use it with --stages table")

    def budget(self, args: argparse.Namespace) -> Budget:
        return budget_of(args.budget, args.seeds)

    def models(self, args: argparse.Namespace) -> tuple[str, ...]:
        return tuple(args.models or MODELS)

    def suffix(self, args: argparse.Namespace) -> str:
        return "" if args.checkpoint == "selected" else f".{args.checkpoint}"

    def known_budgets(self, args: argparse.Namespace) -> dict[str, Budget]:
        budget = self.budget(args)
        return {**budgets(), budget.name: budget}

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        return training_specs(self.budget(args), self.models(args), args.k_curves)

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        budget, models, parts = self.budget(args), self.models(args), args.parts
        # The evaluations need the main runs; the k-curve runs only feed a figure.
        missing = [s.name for s in training_specs(budget, models) if s.tags["k"] is None and s.name not in runs]
        if missing and set(parts) & {"table1", "routes", "attacks"}:
            raise MissingResults(f"runs not finished in {args.results}/runs: {missing}; run the 'train' stage first")
        first = {model: runs[run_name(model, budget.seeds[0])] for model in MODELS if run_name(model, budget.seeds[0]) in runs}
        if "table1" in parts:
            yield Phase("table 1", table_specs(budget, runs, models, args.checkpoint))
        if "routes" in parts and {"DQN-X", "SafeDQN-X"} <= set(models):
            n = budget.attack_scenarios // 2
            yield Phase(
                "route counts",
                [
                    evaluation_of(
                        first[model],
                        routes,
                        ScenarioSet(n, routes, ROUTES_BASE_SEED),
                        checkpoint=args.checkpoint,
                        tags={"model": model, "routes": routes},
                    )
                    for model in ("DQN-X", "SafeDQN-X")
                    for routes in ROUTE_COUNTS
                ],
            )
        if "attacks" in parts and set(MODELS) <= set(models):
            attacks = yield Phase("attacks", attack_plan(first, budget.attack_scenarios))
            yield Phase("strategic attacks", strategic_plan(first, [a for a in attacks if a["figure"] == "probe"]))

    def measure(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> dict[str, Any]:
        if "heatmaps" not in args.parts or args.checkpoint != "selected":
            return {}
        states = heatmap_states(args.results)
        return {} if states is None else {HEATMAPS_FILE: states}

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (f"table1{self.suffix(args)}.json",)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        suffix, outputs = self.suffix(args), {}
        table = evidence.phase("table 1")
        if table:
            # Rows of other budgets, merged in by --stages table --include, are kept.
            kept = evidence.existing.get(f"table1{suffix}.json", [])
            rows = table_rows(table, self.budget(args), evidence.runs)
            outputs[f"table1{suffix}.json"] = merge_rows(kept, rows, self.known_budgets(args))
        routes = evidence.phase("route counts")
        if routes:
            outputs[f"routes{suffix}.json"] = routes
        attacks = evidence.phase("attacks") + evidence.phase("strategic attacks")
        if attacks:
            outputs[f"attacks{suffix}.json"] = [{k: v for k, v in a.items() if k != "preferences"} for a in attacks]
        return outputs

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        suffix, layout = self.suffix(args), ResultsLayout(results)
        name = f"table1{suffix}.json"
        rows = outputs[name]
        for folder in args.include:
            rows = merge_rows(rows, read_json(ResultsLayout(folder).output(name)))
        analysis_path = layout.output("analysis.md")
        analysis = None
        if os.path.exists(analysis_path):
            with open(analysis_path) as f:
                analysis = f.read()
        text = table_document(rows, layout.run_records(), analysis, layout.output(name), self.known_budgets(args))
        return {**({name: rows} if args.include else {}), f"table1{suffix}.md": text}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        if args.checkpoint != "selected":
            return []
        drawn = draw_all(results)
        if not drawn:
            raise MissingResults(
                f"{results} holds none of the saved results the paper's figures are drawn from: runs/*.json, "
                f"routes.json, attacks.json, {HEATMAPS_FILE}, robustness.json, attack_labels.json"
            )
        return drawn


STUDY = PaperStudy()
