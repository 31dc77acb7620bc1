"""Which safety threshold should SafeDQN use? The paper's mean rule against the indifference-aware
rules on FreeFlight, beside DQN (issue 16).

SafeDQN-X (random 3-25 routes, the k = 3 nearest) and SafeDQN-10 (10 fixed routes, every intruder)
train with each rule on each seed, and DQN-X and DQN-10 on the same seeds, all with the settings of
hyperparams/safedqn.yml at its default budget. The mean-rule and DQN runs are the paper study's
runs (the same names and specs), so the ones in ``--results`` are reused. Every model meets the same
1000 ten-route scenarios; both the selected checkpoint (best validation score, the paper study's
protocol) and the last one are evaluated.

    python -m experiments.threshold_rules [--seeds 0 1 2] [--rules mean mean-margin:5% margin:5%]
                                          [--results results] [--processes 2]

Outputs in ``--results``: threshold_rules.json (every evaluation's metrics and the comparisons) and
threshold_rules.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
from collections.abc import Sequence
from typing import Any

from experiments import comparison
from experiments.cli import add_backend_arguments, backend_from_arguments
from experiments.paper import MODELS, budgets, run_name, training_specs
from experiments.records import ResultsLayout, write_json
from experiments.runner import Backend
from experiments.specs import ScenarioSet, TrainSpec, evaluation_of

PAPER_RULE = "mean"
RULES = ("mean", "mean-margin:5%", "margin:5%")
FAMILIES = {"X": ("DQN-X", "SafeDQN-X"), "10": ("DQN-10", "SafeDQN-10")}
#: 1000 ten-route scenarios; the first 500 are Table 1's.
SCENARIOS = ScenarioSet(1000, 10, 200_000)
CHECKPOINTS = ("selected", "last")


def rule_tag(rule: str) -> str:
    """A file-name-safe tag for a rule: "mean-margin:5%" -> "meanmargin5pct"."""
    return re.sub(r"[^A-Za-z0-9.]", "", rule.replace("%", "pct")).replace(".", "p")


def rule_model_name(model: str, rule: str) -> str:
    """The paper study's model name for the mean rule (so its runs are shared), a rule-tagged one otherwise."""
    return model if rule == PAPER_RULE else f"{model}-{rule_tag(rule)}"


def rule_run_name(model: str, rule: str, seed: int) -> str:
    return run_name(rule_model_name(model, rule), seed)


def study_specs(seeds: Sequence[int], rules: Sequence[str] = RULES) -> list[TrainSpec]:
    """DQN-X, DQN-10 and SafeDQN-X, SafeDQN-10 with every rule, on every seed."""
    budget = dataclasses.replace(budgets()["default"], seeds=tuple(seeds))
    base = training_specs(budget, models=[m for pair in FAMILIES.values() for m in pair], k_curves=False)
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
                    spec, name=rule_run_name(model, rule, spec.seed), hyperparameters=hyperparameters,
                    tags={**spec.tags, "rule": rule},
                )  # fmt: skip
            )
    return specs


def run_study(specs: Sequence[TrainSpec], backend: Backend, results: str) -> dict[str, Any]:
    """Train, evaluate both checkpoints of every run on the 1000 scenarios, and compare."""
    backend.run(specs, results, "training")
    layout = ResultsLayout(results)
    runs = {record["name"]: record for record in layout.run_records()}
    evaluations = backend.run(
        [
            evaluation_of(
                runs[spec.name], 10, SCENARIOS, checkpoint=checkpoint, keep_episodes=True,
                tags={"model": spec.tags["model"], "rule": spec.tags.get("rule"), "seed": spec.seed},
            )  # fmt: skip
            for spec in specs
            for checkpoint in CHECKPOINTS
            # The paper study's older default-budget runs kept only their selected checkpoint.
            if os.path.exists(layout.checkpoint(spec.name, checkpoint))
        ],
        results,
        "evaluation",
    )
    output: dict[str, Any] = {"scenarios": dataclasses.asdict(SCENARIOS), "comparisons": {}}
    for family, (dqn, safedqn) in FAMILIES.items():
        for checkpoint in CHECKPOINTS:
            groups: dict[str, list[dict[str, Any]]] = {}
            for e in evaluations:
                if e["checkpoint"] != checkpoint or e["model"] not in (dqn, safedqn):
                    continue
                label = dqn if e["model"] == dqn else f"{safedqn} {e['rule']}"
                groups.setdefault(label, []).append(e)
            labels = [label for label in groups if label != dqn]
            pairs = [(label, dqn) for label in labels] + [
                (label, f"{safedqn} {PAPER_RULE}") for label in labels if label != f"{safedqn} {PAPER_RULE}"
            ]
            pairs = [pair for pair in pairs if pair[1] in groups]
            output["comparisons"][f"{family} {checkpoint}"] = comparison.compare(groups, pairs)
    output["evaluations"] = [{k: v for k, v in e.items() if k != "records"} for e in evaluations]
    write_json(layout.output("threshold_rules.json"), output)
    write_markdown(output, layout.output("threshold_rules.md"), specs)
    return output


def write_markdown(output: dict[str, Any], path: str, specs: Sequence[TrainSpec]) -> None:
    seeds = sorted({spec.seed for spec in specs})
    timesteps = sorted({spec.timesteps for spec in specs})
    rules = list(dict.fromkeys(spec.tags["rule"] for spec in specs if "rule" in spec.tags))
    command = " ".join([
        "python -m experiments.threshold_rules", *(["--seeds", *map(str, seeds)] if seeds != [0, 1, 2] else []),
        *(["--rules", *rules] if rules != list(RULES) else []),
    ])  # fmt: skip
    lines = [
        "# Threshold rules on FreeFlight",
        "",
        f"Training: hyperparams/safedqn.yml, {', '.join(f'{t:,}' for t in timesteps)} transitions per run, seeds {seeds}. "
        f"Evaluation: the same {SCENARIOS.n} paired scenarios with {SCENARIOS.n_routes} routes "
        f"(seeds {SCENARIOS.base_seed}-{SCENARIOS.base_seed + SCENARIOS.n - 1}) for every model. "
        f"Regenerate with `{command}`.",
        "",
    ]
    for name, result in output["comparisons"].items():
        family, checkpoint = name.split()
        routes = "random 3-25 routes, k = 3 (X)" if family == "X" else "10 fixed routes, global state"
        title = f"{routes}, {checkpoint} checkpoint"
        lines.append(comparison.markdown_table(result, title))
    with open(path, "w") as f:
        f.write("\n".join(lines))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.threshold_rules", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--rules", nargs="+", default=list(RULES))
    parser.add_argument("--results", default="results")
    add_backend_arguments(parser)
    args = parser.parse_args(argv)
    with backend_from_arguments(parser, args) as backend:
        output = run_study(study_specs(args.seeds, args.rules), backend, args.results)
    for name, result in output["comparisons"].items():
        print(comparison.markdown_table(result, name))


if __name__ == "__main__":
    main()
