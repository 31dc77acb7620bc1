"""The goal-oriented attack with the paper's label and with ours (issue 15.6).

The paper's goal-oriented attack pushes the goal head's scores away from the action with the highest
clean *safety* value (its reference code's label, ``VecAttack(label="safety")``); our experiments push
them away from the model's own clean action (``label="model"``, the library's default). This study
runs the paper's goal-attack figure (FGSM on every decision, epsilon 0 to 0.1, as
:mod:`experiments.attack_plan`) both ways, on SafeDQN-X and SafeDQN-10 of the default budget, on the
same paired ten-route scenarios as the attack figures (the default budget's 200) and every seed
given, and compares the two labels across seeds (the stronger attack has more collisions and more
max-step episodes).

    python -m experiments.attack_labels [--seeds 0 1 2] [--results results] [--processes 2]

Outputs in ``--results``: attack_labels.json, attack_labels.md and figures/attack_labels.png.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from typing import Any

from experiments import comparison
from experiments.attack_plan import ATTACK_BASE_SEED, ATTACK_ROUTES, EPSILONS
from experiments.cli import add_backend_arguments, backend_from_arguments
from experiments.comparison import percent
from experiments.paper import budgets, run_name
from experiments.records import ResultsLayout, read_json, write_json
from experiments.runner import Backend
from experiments.specs import AttackSpec, EvalSpec, ScenarioSet, evaluation_of

MODELS = ("SafeDQN-X", "SafeDQN-10")
#: Our label (the model's clean action) and the paper's (argmax of the clean safety scores).
LABELS = {"ours (clean action)": "model", "paper (argmax Q_safety)": "safety"}
PANELS = (("collision_rate", "collision rate (%)"), ("conflict_rate", "conflict rate (%)"),
          ("mean_steps", "env steps to the goal"), ("max_step_rate", "max-step rate (%)"))  # fmt: skip


def study_specs(results: str, seeds: Sequence[int], scenarios: ScenarioSet, models: Sequence[str] = MODELS,
                epsilons: Sequence[float] = EPSILONS) -> list[EvalSpec]:  # fmt: skip
    """Every (model, seed, label, epsilon): FGSM on every decision, aimed at the goal head."""
    layout = ResultsLayout(results)
    specs = []
    for model in models:
        for seed in seeds:
            record = read_json(layout.run_record(run_name(model, seed)))
            for name, label in LABELS.items():
                for epsilon in epsilons:
                    attack = AttackSpec(epsilon, "always", "goal", label=None if label == "model" else label)
                    specs.append(evaluation_of(
                        record, ATTACK_ROUTES, scenarios, attack=attack, keep_episodes=True,
                        tags={"model": model, "seed": seed, "label_name": name, "epsilon": epsilon},
                    ))  # fmt: skip
    return specs


def run_study(backend: Backend, results: str, seeds: Sequence[int], scenarios: ScenarioSet, models: Sequence[str] = MODELS,
              epsilons: Sequence[float] = EPSILONS, reps: int = 2000) -> dict[str, Any]:  # fmt: skip
    """Evaluate, pool over seeds, and compare the paper's label with ours per model and epsilon."""
    evaluations = backend.run(study_specs(results, seeds, scenarios, models, epsilons), results, "attack labels")
    output: dict[str, Any] = {"scenarios": {"n": scenarios.n, "n_routes": scenarios.n_routes,
                                            "base_seed": scenarios.base_seed},
                              "seeds": list(seeds), "models": list(models), "labels": LABELS, "cells": []}  # fmt: skip
    paper, ours = list(LABELS)[1], list(LABELS)[0]
    for model in models:
        for epsilon in epsilons:
            groups = {label: [e for e in evaluations if (e["model"], e["label_name"], e["epsilon"]) == (model, label, epsilon)]
                      for label in LABELS}  # fmt: skip
            compared = comparison.compare(groups, [(paper, ours)] if epsilon > 0 and len(seeds) > 1 else [], reps=reps)
            output["cells"].append({"model": model, "epsilon": epsilon, "comparison": compared})
    write_json(ResultsLayout(results).output("attack_labels.json"), output)
    write_markdown(output, ResultsLayout(results).output("attack_labels.md"))
    figure(output, ResultsLayout(results))
    return output


def write_markdown(output: dict[str, Any], path: str) -> None:
    """The pooled rates of both labels per model and epsilon, and the probability that the paper's label
    gives the worse outcome (more collisions, less success) than ours."""
    lines = [
        "# The goal-oriented attack: the paper's label against ours", "",
        f"FGSM on every decision aimed at the goal head, {output['scenarios']['n']} paired "
        f"{output['scenarios']['n_routes']}-route scenarios (seeds from {output['scenarios']['base_seed']}), model seeds "
        f"{output['seeds']}, selected checkpoints of the default budget. Rates pool the episodes of every seed [95% CI "
        "over episodes]. P(paper > ours) is rliable's probability that the paper's label gives the higher rate "
        "(collisions, max-step) across seeds, with its interval. Regenerate with `python -m experiments.attack_labels`.",
        "", "| model | epsilon | label | collisions | conflicts | success | max-step | steps to goal | "
        "P(paper more collisions) | P(paper more max-step) |", "|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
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
                    f"{1 - improvements[m]['ci'][0]:.2f}]" for m in ("collision_rate", "max_step_rate")
                ]  # fmt: skip
            lines.append(
                f"| {cell['model']} | {cell['epsilon']:g} | {label} | "
                f"{percent(pooled['collision_rate'], ci['collision_rate'])} | {100 * pooled['conflict_rate']:.2f}% | "
                f"{percent(pooled['success_rate'])} | {percent(pooled['max_step_rate'])} | {pooled['mean_steps']:.0f} | "
                f"{probabilities[0]} | {probabilities[1]} |"
            )
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def figure(output: dict[str, Any], layout: ResultsLayout) -> str:
    """figures/attack_labels.png: the paper's four panels against epsilon, both labels, both models."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with plt.style.context("default"):
        fig, axes = plt.subplots(2, 2, figsize=(9, 6.4))
        for ax, (metric, title) in zip(axes.flat, PANELS, strict=True):
            for model in output["models"]:
                for label, style in zip(LABELS, ("-", "--"), strict=True):
                    cells = [c for c in output["cells"] if c["model"] == model]
                    x = [c["epsilon"] for c in cells]
                    scale = 1 if metric == "mean_steps" else 100
                    y = [scale * c["comparison"]["models"][label]["pooled"][metric] for c in cells]
                    ax.plot(x, y, style, marker="o", label=f"{model}, {label}")
            ax.set_xlabel("epsilon (FGSM on the goal head, every decision)")
            ax.set_ylabel(title)
            ax.grid(alpha=0.3)
        axes.flat[0].legend(fontsize=7)
        fig.suptitle(f"Goal-oriented attack labels, seeds {output['seeds']}, {output['scenarios']['n']} paired scenarios",
                     fontsize=9)  # fmt: skip
        fig.tight_layout()
        os.makedirs(layout.figures, exist_ok=True)
        path = os.path.join(layout.figures, "attack_labels.png")
        fig.savefig(path, dpi=120, metadata={"Software": None})
        plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.attack_labels", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--results", default="results")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples of rliable's cross-seed intervals")
    add_backend_arguments(parser)
    args = parser.parse_args(argv)
    scenarios = ScenarioSet(budgets()["default"].attack_scenarios, ATTACK_ROUTES, ATTACK_BASE_SEED)
    with backend_from_arguments(parser, args) as backend:
        run_study(backend, args.results, args.seeds, scenarios, reps=args.reps)
    with open(ResultsLayout(args.results).output("attack_labels.md")) as f:
        print(f.read())


if __name__ == "__main__":
    main()
