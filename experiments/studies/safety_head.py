"""What the safety head buys: SafeDQN-X with the library's default rule and with the paper's mean rule,
against DQN-X with the same dueling head and plain DQN-X, at the paper's budget over five seeds.

Four models, each trained for 1.6 million transitions (the paper's budget) on every seed:

* SafeDQN-X-meanmargin5pct: SafeDQN-X with the library's default threshold rule, ``mean-margin:5%``;
* SafeDQN-X: the paper's ``mean`` rule (the paper study's runs, reused);
* DQN-X-dueling: DQN-X with SafeDQN's dueling head (:class:`sb3_safedqn.common.dueling.DuelingDQNPolicy`),
  the control: a DQN of the same architecture without the safety head (the networks study's runs);
* DQN-X: SB3's DQN (the paper study's runs).

Every finished run meets the same 1000 paired ten-route scenarios at its selected and its last
checkpoint. Each SafeDQN-X model is compared with DQN-X-dueling and with DQN-X, and the dueling
DQN with DQN-X, across seeds: per-seed values, rliable's IQM and probability of improvement, and
the exact permutation test of the per-seed values (with 5 seeds against 5 the smallest two-sided
p-value is 1/126; with fewer seeds the table says "not testable" where 5% is out of reach).

Sample efficiency comes from the runs' validation curves (100 ten-route scenarios every 200,000
transitions): the first point at which a run reaches both 95% success and at most 2% collisions,
and the area under its success curve (the mean validation success over the points, so 1 is a
run that succeeds everywhere from the first point), each per seed and tested across seeds.

    python -m experiments safety_head [--seeds 0 1 2 3 4] [--results results/paper] [--stages ...]

Outputs in ``--results``: safety_head.{json,md} and figures/safety_head_curves.png.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from experiments.analysis.comparison import compare_evaluations, markdown_document, significance
from experiments.analysis.formatting import percent
from experiments.figures.paper import figure_learning_curves
from experiments.jobs.records import CHECKPOINTS
from experiments.jobs.specs import TrainSpec
from experiments.studies import networks
from experiments.studies.common import (
    Budget,
    add_reps_argument,
    add_scenarios_argument,
    budget_of,
    comparison_runs,
    comparison_specs,
    run_name,
    scenarios_of,
)
from experiments.studies.study import Evidence, MissingResults, Phase, Plan, Study
from experiments.studies.threshold_rules import rule_model_name
from sb3_safedqn.common.safety import DEFAULT_THRESHOLD
from sb3_safedqn.evaluation import ALPHA, permutation_test

DEFAULT_RULE_MODEL = rule_model_name("SafeDQN-X", DEFAULT_THRESHOLD)
DUELING = "DQN-X-dueling"
#: The models, in the tables' order.
MODELS = (DEFAULT_RULE_MODEL, "SafeDQN-X", DUELING, "DQN-X")
#: (model, baseline): each SafeDQN-X against the control and against SB3's DQN, and what the dueling head does.
PAIRS = (
    (DEFAULT_RULE_MODEL, DUELING),
    ("SafeDQN-X", DUELING),
    (DEFAULT_RULE_MODEL, "DQN-X"),
    ("SafeDQN-X", "DQN-X"),
    (DUELING, "DQN-X"),
)
#: A run "flies" from the first validation point with at least this success and at most this collision rate.
QUALITY = {"success_rate": 0.95, "collision_rate": 0.02}
#: The early validation point the sample-efficiency table reports.
EARLY = 200_000
OUTPUT = "safety_head"


def study_specs(seeds: Sequence[int], budget: str | Budget = "paper") -> list[TrainSpec]:
    """DQN-X, SafeDQN-X and DQN-X-dueling (the networks study's dueling variant, the same runs), and SafeDQN-X
    with the default rule, on every seed, at ``budget`` (the paper's by default)."""
    specs = networks.study_specs(seeds, budget_of(budget, seeds), "dueling")
    default_rule = [
        dataclasses.replace(
            spec,
            name=run_name(DEFAULT_RULE_MODEL, spec.seed),
            hyperparameters={**spec.hyperparameters, "safety_threshold": DEFAULT_THRESHOLD},
            tags={**spec.tags, "model": DEFAULT_RULE_MODEL, "rule": DEFAULT_THRESHOLD},
        )
        for spec in specs
        if spec.tags["model"] == "SafeDQN-X"
    ]
    return specs + default_rule


def first_quality(curve: Sequence[Mapping[str, Any]]) -> int | None:
    """The transitions of the first validation point that meets :data:`QUALITY` (None: none does)."""
    for point in curve:
        if point["success_rate"] >= QUALITY["success_rate"] and point["collision_rate"] <= QUALITY["collision_rate"]:
            return int(point["timesteps"])
    return None


def success_area(curve: Sequence[Mapping[str, Any]]) -> float:
    """The area under the validation-success curve over the budget, from its first point: the mean of
    the trapezoids between points, so that equally spaced points weigh alike."""
    steps = [float(point["timesteps"]) for point in curve]
    values = [float(point["success_rate"]) for point in curve]
    if len(steps) < 2:
        return values[0]
    pieces = zip(steps[:-1], steps[1:], values[:-1], values[1:], strict=True)
    area = sum((b - a) * (u + v) / 2 for a, b, u, v in pieces)
    return area / (steps[-1] - steps[0])


def sample_efficiency(runs: Sequence[Mapping[str, Any]], models: Sequence[str]) -> dict[str, Any]:
    """Per model: its seeds, each seed's first point at :data:`QUALITY` and success area; then each
    pair of :data:`PAIRS` tested on the success area (higher is better) by the exact permutation test."""
    per_model: dict[str, Any] = {}
    for model in models:
        mine = sorted((r for r in runs if r["model"] == model), key=lambda r: r["seed"])
        per_model[model] = {
            "seeds": [r["seed"] for r in mine],
            "first_quality": [first_quality(r["curve"]) for r in mine],
            "success_area": [success_area(r["curve"]) for r in mine],
            "success_at_200k": [next((p["success_rate"] for p in r["curve"] if p["timesteps"] == EARLY), None) for r in mine],
        }
    tests = []
    for model, baseline in PAIRS:
        if model in per_model and baseline in per_model:
            test = permutation_test(per_model[model]["success_area"], per_model[baseline]["success_area"])
            tests.append(
                {
                    "model": model,
                    "baseline": baseline,
                    "metric": "success_area",
                    "runs": [len(per_model[model]["seeds"]), len(per_model[baseline]["seeds"])],
                    "p_better": test.p_better,
                    "p_two_sided": test.p_two_sided,
                    "testable": test.testable(ALPHA),
                }
            )
    return {"quality": QUALITY, "models": per_model, "tests": tests}


def _transitions(value: int | None) -> str:
    return "never" if value is None else f"{value / 1e6:g}M"


def efficiency_markdown(efficiency: Mapping[str, Any]) -> list[str]:
    """The sample-efficiency table and its tests."""
    quality = efficiency["quality"]
    lines = [
        "## Sample efficiency (validation curves, 100 ten-route scenarios every 200,000 transitions)",
        "",
        f"First point at >= {percent(quality['success_rate'])} success and <= {percent(quality['collision_rate'])} "
        "collisions, per seed; validation success at 200,000 transitions, per seed; the area under the success "
        "curve (1: full success from the first point), per seed and its mean over seeds.",
        "",
        "| model | seeds | first point at quality | success at 200k | success area | mean area |",
        "|---|---|---|---|---|---|",
    ]
    for model, entry in efficiency["models"].items():
        areas = entry["success_area"]
        early = ", ".join("-" if v is None else percent(v) for v in entry["success_at_200k"])
        lines.append(
            f"| {model} | {len(entry['seeds'])} | {', '.join(_transitions(v) for v in entry['first_quality'])} | {early} | "
            f"{', '.join(f'{a:.3f}' for a in areas)} | {sum(areas) / len(areas):.3f} |"
        )
    lines += [
        "",
        "| model | baseline | success area: exact p (model better, one-sided) | two-sided | significant |",
        "|---|---|---|---|---|",
    ]
    for test in efficiency["tests"]:
        verdict = significance(test["p_two_sided"], test["testable"], test["runs"])
        lines.append(
            f"| {test['model']} | {test['baseline']} | {test['p_better']:.3g} | {test['p_two_sided']:.3g} | {verdict} |"
        )
    return lines + [""]


def markdown(output: Mapping[str, Any], results: str) -> str:
    """safety_head.md: the runs, the command that regenerates it, the comparisons and the sample efficiency."""
    scenarios, seeds = output["scenarios"], output["seeds"]
    per_model = ", ".join(f"{m} {output['sample_efficiency']['models'][m]['seeds']}" for m in output["models"])
    header = [
        "# What the safety head buys: SafeDQN-X against a DQN-X with the same dueling head",
        "",
        f"{output['timesteps']:,} transitions per run (the paper's budget); seeds per model: {per_model}. Every run "
        f"meets the same {scenarios['n']} paired {scenarios['n_routes']}-route scenarios (seeds {scenarios['base_seed']}+) "
        "at its selected and its last checkpoint. Rates pool the episodes of every seed [95% CI over episodes]; IQMs, "
        "probabilities of improvement and the exact permutation tests are over seeds. Regenerate with "
        f"`python -m experiments safety_head --results {results} --seeds {' '.join(map(str, seeds))} "
        "--stages table`.",
        "",
        *efficiency_markdown(output["sample_efficiency"]),
        "## At the selected and the last checkpoint (1000 paired scenarios)",
        "",
    ]
    return markdown_document(header, output["comparisons"])


class SafetyHeadStudy(Study):
    __doc__ = __doc__
    name = "safety_head"
    results = "results/paper"
    seeds = (0, 1, 2, 3, 4)

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        add_reps_argument(parser)
        add_scenarios_argument(parser)

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        return study_specs(args.seeds)

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        chosen = comparison_runs(runs.values(), MODELS, seeds=args.seeds)
        yield Phase("evaluation", comparison_specs(chosen, MODELS, scenarios_of(args), CHECKPOINTS))

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (f"{OUTPUT}.json",)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        chosen = comparison_runs(evidence.runs.values(), MODELS, seeds=args.seeds)
        compared = compare_evaluations(evidence.evaluations, MODELS, DUELING, CHECKPOINTS, pairs=PAIRS, reps=args.reps)
        timesteps = {r["timesteps"] for r in chosen}
        if len(timesteps) != 1:
            raise ValueError(f"the runs compared were trained for different budgets: {sorted(timesteps)}")
        output = {
            "scenarios": dataclasses.asdict(scenarios_of(args)),
            "seeds": sorted({r["seed"] for r in chosen}),
            "models": list(MODELS),
            "timesteps": timesteps.pop(),
            "sample_efficiency": sample_efficiency(chosen, MODELS),
            "comparisons": compared["comparisons"],
            "evaluations": compared["evaluations"],
        }
        return {f"{OUTPUT}.json": output}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {f"{OUTPUT}.md": markdown(outputs[f"{OUTPUT}.json"], str(args.results))}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        path = figure_learning_curves(str(args.results), MODELS, f"{OUTPUT}_curves.png")
        if path is None:
            raise MissingResults(f"{args.results} has no finished run of {list(MODELS)} to draw the curves from")
        return [path]


STUDY = SafetyHeadStudy()
