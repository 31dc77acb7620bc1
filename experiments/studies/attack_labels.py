"""The goal-oriented attack with the paper's label and with ours.

The paper's goal-oriented attack pushes the goal head's scores away from the action with the highest
clean *safety* value (its reference code's label, ``VecAttack(label="safety")``); our experiments push
them away from the model's own clean action (``label="model"``, the library's default). This study
runs the paper's goal-attack figure (FGSM on every decision, epsilon 0 to 0.1, as
:mod:`experiments.studies.paper`'s attacks) both ways, on SafeDQN-X and SafeDQN-10 of the default budget, on the
same paired ten-route scenarios as the attack figures (the default budget's 200) and every seed
given, and compares the two labels across seeds (the stronger attack has more collisions and more
max-step episodes).

    python -m experiments attack_labels [--seeds 0 1 2] [--results results] [--processes 2]

Outputs in ``--results``: attack_labels.json, attack_labels.md and figures/attack_labels.png.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping, Sequence
from typing import Any

from experiments.analysis.comparison import compare
from experiments.analysis.formatting import percent
from experiments.figures.paper import figure_attack_labels
from experiments.jobs.specs import AttackSpec, EvalSpec, ScenarioSet, evaluation_of
from experiments.studies.common import (
    ATTACK_BASE_SEED,
    ATTACK_ROUTES,
    FIGURE_EPSILONS,
    add_reps_argument,
    budgets,
    run_name,
)
from experiments.studies.study import Evidence, MissingResults, Phase, Plan, Study

ATTACKED_MODELS = ("SafeDQN-X", "SafeDQN-10")
#: Our label (the model's clean action) and the paper's (argmax of the clean safety scores).
LABELS = {"ours (clean action)": "model", "paper (argmax Q_safety)": "safety"}
OUTPUT = "attack_labels.json"


def study_specs(
    runs: Mapping[str, dict[str, Any]],
    seeds: Sequence[int],
    scenarios: ScenarioSet,
    models: Sequence[str] = ATTACKED_MODELS,
    epsilons: Sequence[float] = FIGURE_EPSILONS,
) -> list[EvalSpec]:
    """Every (model, seed, label, epsilon): FGSM on every decision, aimed at the goal head."""
    specs = []
    for model in models:
        for seed in seeds:
            record = runs[run_name(model, seed)]
            for name, label in LABELS.items():
                for epsilon in epsilons:
                    attack = AttackSpec(epsilon, "always", "goal", label=None if label == "model" else label)
                    specs.append(
                        evaluation_of(
                            record,
                            ATTACK_ROUTES,
                            scenarios,
                            attack=attack,
                            keep_episodes=True,
                            tags={"model": model, "seed": seed, "label_name": name, "epsilon": epsilon},
                        )
                    )
    return specs


def markdown(output: Mapping[str, Any]) -> str:
    """The pooled rates of both labels per model and epsilon, and the probability that the paper's label
    gives the worse outcome (more collisions, less success) than ours."""
    lines = [
        "# The goal-oriented attack: the paper's label against ours",
        "",
        f"FGSM on every decision aimed at the goal head, {output['scenarios']['n']} paired "
        f"{output['scenarios']['n_routes']}-route scenarios (seeds from {output['scenarios']['base_seed']}), model seeds "
        f"{output['seeds']}, selected checkpoints of the default budget. Rates pool the episodes of every seed [95% CI "
        "over episodes]. P(paper > ours) is rliable's probability that the paper's label gives the higher rate "
        "(collisions, max-step) across seeds, with its interval. Regenerate with `python -m experiments.attack_labels`.",
        "",
        "| model | epsilon | label | collisions | conflicts | success | max-step | steps to goal | "
        "P(paper more collisions) | P(paper more max-step) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for cell in output["cells"]:
        improvements = {i["metric"]: i for i in cell["comparison"]["improvements"]}
        for index, (label, data) in enumerate(cell["comparison"]["models"].items()):
            pooled = data["pooled"]
            ci = pooled["ci"]
            probabilities = ["", ""]
            if index == 1 and improvements:
                # rliable's P(model improves on baseline) counts lower rates as better for these metrics:
                # P(paper has more) = 1 - P(paper improves).
                probabilities = [
                    f"{1 - improvements[m]['probability']:.2f} [{1 - improvements[m]['ci'][1]:.2f}, "
                    f"{1 - improvements[m]['ci'][0]:.2f}]"
                    for m in ("collision_rate", "max_step_rate")
                ]
            lines.append(
                f"| {cell['model']} | {cell['epsilon']:g} | {label} | "
                f"{percent(pooled['collision_rate'], ci['collision_rate'])} | {percent(pooled['conflict_rate'], digits=2)} | "
                f"{percent(pooled['success_rate'])} | {percent(pooled['max_step_rate'])} | {pooled['mean_steps']:.0f} | "
                f"{probabilities[0]} | {probabilities[1]} |"
            )
    return "\n".join(lines) + "\n"


class AttackLabelsStudy(Study):
    __doc__ = __doc__
    name = "attack_labels"
    stages = ("evaluate", "table", "figures")
    seeds = (0, 1, 2)

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        add_reps_argument(parser)
        parser.add_argument("--models", nargs="+", choices=list(ATTACKED_MODELS), default=list(ATTACKED_MODELS))
        parser.add_argument("--epsilons", type=float, nargs="+", default=list(FIGURE_EPSILONS))
        parser.add_argument(
            "--scenarios",
            type=int,
            default=budgets()["default"].attack_scenarios,
            help="paired ten-route scenarios (default: the attack figures' of the default budget)",
        )

    def scenarios(self, args: argparse.Namespace) -> ScenarioSet:
        return ScenarioSet(args.scenarios, ATTACK_ROUTES, ATTACK_BASE_SEED)

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        yield Phase("attack labels", study_specs(runs, args.seeds, self.scenarios(args), args.models, args.epsilons))

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (OUTPUT,)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        scenarios = self.scenarios(args)
        output: dict[str, Any] = {
            "scenarios": {"n": scenarios.n, "n_routes": scenarios.n_routes, "base_seed": scenarios.base_seed},
            "seeds": list(args.seeds),
            "models": list(args.models),
            "labels": LABELS,
            "cells": [],
        }
        paper, ours = list(LABELS)[1], list(LABELS)[0]
        evaluations = evidence.evaluations
        for model in args.models:
            for epsilon in args.epsilons:
                groups = {
                    label: [e for e in evaluations if (e["model"], e["label_name"], e["epsilon"]) == (model, label, epsilon)]
                    for label in LABELS
                }
                pairs = [(paper, ours)] if epsilon > 0 and len(args.seeds) > 1 else []
                output["cells"].append(
                    {"model": model, "epsilon": epsilon, "comparison": compare(groups, pairs, reps=args.reps)}
                )
        return {OUTPUT: output}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {"attack_labels.md": markdown(outputs[OUTPUT])}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        path = figure_attack_labels(results)
        if path is None and not os.path.exists(os.path.join(results, OUTPUT)):
            raise MissingResults(f"{results} has no {OUTPUT}, the data the figure is drawn from: run the evaluate stage first")
        return [] if path is None else [path]


STUDY = AttackLabelsStudy()
