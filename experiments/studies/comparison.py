"""Compare finished runs across seeds: every model on the same paired scenarios (1000 with 10 routes
by default), clean or under an attack on every decision, at the selected and the last checkpoint.

    python -m experiments comparison --results results/paper --models DQN-X SafeDQN-X --baseline DQN-X --name paper_budget_x
    python -m experiments comparison --results results/paper --models DQN-X SafeDQN-X --baseline DQN-X \\
        --name paper_budget_x_pgd0.03 --attack-epsilon 0.03 --perturbation pgd

Each model is compared with ``--baseline`` (rliable's IQMs and probability of improvement); under an
attack, each model meets every target it has, and the target that gave it the most collisions is the
one compared. Outputs in ``--results``: <name>.json, <name>.md and, for clean ten-route
comparisons, figures/<name>_curves.png (the runs' validation curves).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Mapping
from typing import Any

from experiments.analysis.comparison import compare_evaluations, markdown_table
from experiments.figures.paper import figure_learning_curves
from experiments.jobs.records import CHECKPOINTS
from experiments.jobs.specs import PERTURBATIONS, AttackSpec, attack_to_dict
from experiments.studies.common import TEST_SCENARIOS, add_scenarios_argument, comparison_runs, comparison_specs, scenarios_of
from experiments.studies.study import Evidence, Phase, Plan, Study


def attack_of(args: argparse.Namespace) -> AttackSpec | None:
    """The attack of every evaluation (its target is each model's own), or None for clean ones."""
    if args.attack_epsilon is None:
        return None
    return AttackSpec(args.attack_epsilon, "always", "total", perturbation=args.perturbation)


def curves(args: argparse.Namespace) -> bool:
    """Whether the study draws the runs' training curves: for clean ten-route comparisons (the validation
    curves do not depend on the evaluation's settings, so one figure serves the others)."""
    return args.attack_epsilon is None and args.routes == TEST_SCENARIOS.n_routes


def markdown(output: Mapping[str, Any], args: argparse.Namespace) -> str:
    """<name>.md: the runs, the command that regenerates it, and each checkpoint's comparison."""
    seeds = sorted({e["seed"] for e in output["evaluations"]})
    attacked = args.attack_epsilon is not None
    lines = [
        f"# {' vs '.join(args.models)}",
        "",
        f"Runs of `{args.results}`, seeds {seeds}; every model on the same {output['scenarios']['n']} paired scenarios "
        f"with {output['scenarios']['n_routes']} routes (seeds from {output['scenarios']['base_seed']}). "
        "Regenerate with `python -m experiments.comparison "
        f"--results {args.results} --models {' '.join(args.models)} --baseline {args.baseline} --name {args.name}"
        + (f" --routes {args.routes}" if args.routes != TEST_SCENARIOS.n_routes else "")
        + (f" --attack-epsilon {args.attack_epsilon} --perturbation {args.perturbation}" if attacked else "")
        + "`.",
        "",
    ]
    if curves(args):
        lines += [f"Training curves (validation): `figures/{args.name}_curves.png`.", ""]
    if attacked:
        lines += [
            f"Under {args.perturbation.upper()} at epsilon {args.attack_epsilon} on every decision; each model under the "
            f"target that gave it the most collisions: {output['strongest_target']}.",
            "",
        ]
    for checkpoint, result in output["comparisons"].items():
        lines.append(markdown_table(result, f"{checkpoint} checkpoint"))
    return "\n".join(lines)


class ComparisonStudy(Study):
    __doc__ = __doc__
    name = "comparison"
    stages = ("evaluate", "table", "figures")

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--models", nargs="+", required=True, help="the models (the runs' model field)")
        parser.add_argument("--baseline", required=True, help="the model every other one is compared with")
        parser.add_argument("--name", default="comparison", help="output file stem in --results (<name>.json, <name>.md)")
        parser.add_argument("--routes", type=int, default=TEST_SCENARIOS.n_routes, help="routes of the paired scenarios")
        parser.add_argument("--attack-epsilon", type=float, default=None, help="evaluate under an attack on every decision")
        parser.add_argument("--perturbation", choices=PERTURBATIONS, default="fgsm")
        add_scenarios_argument(parser)

    def check(self, parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
        if args.baseline not in args.models:
            parser.error(f"--baseline {args.baseline} is not among --models {args.models}")

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        chosen = comparison_runs(runs.values(), args.models)
        yield Phase(
            "evaluation", comparison_specs(chosen, args.models, scenarios_of(args, args.routes), CHECKPOINTS, attack_of(args))
        )

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (f"{args.name}.json",)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        attack = attack_of(args)
        compared = compare_evaluations(evidence.evaluations, args.models, args.baseline, CHECKPOINTS, attack is not None)
        output: dict[str, Any] = {"scenarios": dataclasses.asdict(scenarios_of(args, args.routes))}
        output["comparisons"] = compared["comparisons"]
        if attack is not None:
            output["attack"] = attack_to_dict(attack)
            output["strongest_target"] = compared["strongest_target"]
        output["evaluations"] = compared["evaluations"]
        return {f"{args.name}.json": output}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {f"{args.name}.md": markdown(outputs[f"{args.name}.json"], args)}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        path = figure_learning_curves(results, tuple(args.models), f"{args.name}_curves.png") if curves(args) else None
        return [] if path is None else [path]


STUDY = ComparisonStudy()
