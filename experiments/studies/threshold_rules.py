"""Which safety threshold should SafeDQN use? The paper's mean rule against the indifference-aware
rules on FreeFlight, beside DQN.

SafeDQN-X (random 3-25 routes, the k = 3 nearest) and SafeDQN-10 (10 fixed routes, every intruder)
train with each rule on each seed, and DQN-X and DQN-10 on the same seeds, all with the settings of
hyperparams/safedqn.yml at its default budget. The mean-rule and DQN runs are the paper study's
runs (the same names and specs), so the ones in ``--results`` are reused. Every model meets the same
1000 ten-route scenarios; both the selected checkpoint (best validation score, the paper study's
protocol) and the last one are evaluated.

    python -m experiments threshold_rules [--seeds 0 1 2] [--rules mean mean-margin:5% margin:5%]
                                          [--results results] [--processes 2]

Outputs in ``--results``: threshold_rules.json (every evaluation's metrics and the comparisons) and
threshold_rules.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
from collections.abc import Mapping, Sequence
from typing import Any

from experiments.analysis.comparison import compare, markdown_table
from experiments.jobs.records import CHECKPOINTS, ResultsLayout
from experiments.jobs.specs import TrainSpec, evaluation_of
from experiments.studies.common import (
    MODELS,
    PAPER_RULE,
    add_scenarios_argument,
    budget_of,
    run_name,
    scenarios_of,
    training_specs,
)
from experiments.studies.study import Evidence, Phase, Plan, Study

MEAN_RULE = PAPER_RULE["safety_threshold"]
RULES = (MEAN_RULE, "mean-margin:5%", "margin:5%")
#: Each family's DQN and SafeDQN model.
FAMILIES = {"X": ("DQN-X", "SafeDQN-X"), "10": ("DQN-10", "SafeDQN-10")}
OUTPUT = "threshold_rules.json"
#: The seeds of the study's runs unless ``--seeds`` says others (the default budget's three).
SEEDS = (0, 1, 2)


def rule_tag(rule: str) -> str:
    """A file-name-safe tag for a rule: "mean-margin:5%" -> "meanmargin5pct"."""
    return re.sub(r"[^A-Za-z0-9.]", "", rule.replace("%", "pct")).replace(".", "p")


def rule_model_name(model: str, rule: str) -> str:
    """The paper study's model name for the mean rule (so its runs are shared), a rule-tagged one otherwise."""
    return model if rule == MEAN_RULE else f"{model}-{rule_tag(rule)}"


def rule_run_name(model: str, rule: str, seed: int) -> str:
    return run_name(rule_model_name(model, rule), seed)


def model_label(model: str, rule: str | None) -> str:
    """A model's label in the comparisons: the DQN model's name, or ``"<SafeDQN model> <rule>"``."""
    return model if rule is None else f"{model} {rule}"


def comparison_label(family: str, checkpoint: str) -> str:
    """The label of a family's comparison at a checkpoint in threshold_rules.json (``"X selected"``)."""
    return f"{family} {checkpoint}"


def study_specs(seeds: Sequence[int], rules: Sequence[str] = RULES) -> list[TrainSpec]:
    """DQN-X, DQN-10 and SafeDQN-X, SafeDQN-10 with every rule, on every seed."""
    base = training_specs(budget_of("default", seeds), models=[m for pair in FAMILIES.values() for m in pair], k_curves=False)
    specs = []
    for spec in base:
        model = spec.tags["model"]
        if MODELS[model].algorithm == "DQN":
            specs.append(spec)
            continue
        for rule in rules:
            hyperparameters = {**spec.hyperparameters, "safety_threshold": rule}
            specs.append(
                dataclasses.replace(
                    spec,
                    name=rule_run_name(model, rule, spec.seed),
                    hyperparameters=hyperparameters,
                    tags={**spec.tags, "rule": rule},
                )
            )
    return specs


def markdown(output: Mapping[str, Any], specs: Sequence[TrainSpec]) -> str:
    """threshold_rules.md: the settings, the command that regenerates it, and each family's comparisons."""
    seeds = sorted({spec.seed for spec in specs})
    timesteps = sorted({spec.timesteps for spec in specs})
    rules = list(dict.fromkeys(spec.tags["rule"] for spec in specs if "rule" in spec.tags))
    command = " ".join(
        [
            "python -m experiments.threshold_rules",
            *(["--seeds", *map(str, seeds)] if seeds != list(SEEDS) else []),
            *(["--rules", *rules] if rules != list(RULES) else []),
        ]
    )
    scenarios = output["scenarios"]
    lines = [
        "# Threshold rules on FreeFlight",
        "",
        f"Training: hyperparams/safedqn.yml, {', '.join(f'{t:,}' for t in timesteps)} transitions per run, seeds {seeds}. "
        f"Evaluation: the same {scenarios['n']} paired scenarios with {scenarios['n_routes']} routes "
        f"(seeds {scenarios['base_seed']}-{scenarios['base_seed'] + scenarios['n'] - 1}) for every model. "
        f"Regenerate with `{command}`.",
        "",
    ]
    cells = {comparison_label(family, checkpoint): (family, checkpoint) for family in FAMILIES for checkpoint in CHECKPOINTS}
    for label, result in output["comparisons"].items():
        family, checkpoint = cells[label]
        routes = "random 3-25 routes, k = 3 (X)" if family == "X" else "10 fixed routes, global state"
        lines.append(markdown_table(result, f"{routes}, {checkpoint} checkpoint"))
    return "\n".join(lines)


class ThresholdRulesStudy(Study):
    __doc__ = __doc__
    name = "threshold_rules"
    seeds = SEEDS

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--rules", nargs="+", default=list(RULES), help="SafeDQN's safety_threshold rules")
        add_scenarios_argument(parser)

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        return study_specs(args.seeds, args.rules)

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        layout, scenarios = ResultsLayout(args.results), scenarios_of(args)
        yield Phase(
            "evaluation",
            [
                evaluation_of(
                    runs[spec.name],
                    scenarios.n_routes,
                    scenarios,
                    checkpoint=checkpoint,
                    keep_episodes=True,
                    tags={"model": spec.tags["model"], "rule": spec.tags.get("rule"), "seed": spec.seed},
                )
                for spec in self.training_specs(args)
                for checkpoint in CHECKPOINTS
                # The paper study's older default-budget runs kept only their selected checkpoint.
                if os.path.exists(layout.checkpoint(spec.name, checkpoint))
            ],
        )

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (OUTPUT,)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        evaluations = evidence.evaluations
        output: dict[str, Any] = {"scenarios": dataclasses.asdict(scenarios_of(args)), "comparisons": {}}
        for family, (dqn, safedqn) in FAMILIES.items():
            for checkpoint in CHECKPOINTS:
                groups: dict[str, list[dict[str, Any]]] = {}
                for e in evaluations:
                    if e["checkpoint"] == checkpoint and e["model"] in (dqn, safedqn):
                        groups.setdefault(model_label(e["model"], e["rule"] if e["model"] == safedqn else None), []).append(e)
                mean = model_label(safedqn, MEAN_RULE)
                labels = [label for label in groups if label != dqn]
                pairs = [(label, dqn) for label in labels] + [(label, mean) for label in labels if label != mean]
                pairs = [pair for pair in pairs if pair[1] in groups]
                output["comparisons"][comparison_label(family, checkpoint)] = compare(groups, pairs)
        output["evaluations"] = [{k: v for k, v in e.items() if k != "records"} for e in evaluations]
        return {OUTPUT: output}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {"threshold_rules.md": markdown(outputs[OUTPUT], self.training_specs(args))}


STUDY = ThresholdRulesStudy()
