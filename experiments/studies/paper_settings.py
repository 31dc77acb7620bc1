"""The paper's training settings at the paper's budget, and one change at a time from them to ours.

The paper's settings, for SafeDQN-X and DQN-X: absolute positions and the sparse reward (no
progress shaping), the env's default conflict penalty, residual hidden layers, and a learning
rate of 1e-4 decayed by 0.9999 (:data:`PAPER_LEARNING_RATE`, read as every 80 transitions, about an
episode). Ours are hyperparams/safedqn.yml's: relative positions, the progress shaping, the
paper-scale conflict penalty, plain layers and a constant 3e-4. Each ablation run starts from the
paper's settings and takes one of ours (:data:`CHANGES`); the run with all of ours is the paper
study's (``results/paper``, the same names and specs, so it is reused). ``--without`` adds the
opposite runs: all of ours but one (``<model>-without-<change>``), for instance the shaping's effect
on a model that learns (its path length: the path_length study).

    python -m experiments paper_settings [--budget paper] [--seeds 0 1] [--results results/paper]
                                         [--changes relative shaping conflict plain lr] [--without shaping]
                                         [--stages train,evaluate,table,figures]

Outputs in ``--results``: paper_settings.json, paper_settings.md and figures/paper_settings_curves.png
(``--name`` changes the stem: a study of other seeds beside the committed one).
Every run is resumable; the evaluation takes the runs that have finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Container, Mapping, Sequence
from typing import Any

from experiments.analysis.comparison import compare_evaluations, markdown_document
from experiments.figures.paper import figure_learning_curves
from experiments.jobs.records import ResultsLayout
from experiments.jobs.settings import load_settings
from experiments.jobs.specs import TrainSpec
from experiments.studies.common import (
    X_MODELS,
    Budget,
    add_budget_argument,
    add_reps_argument,
    add_scenarios_argument,
    budget_of,
    comparison_runs,
    comparison_specs,
    run_name,
    scenarios_of,
    training_specs,
)
from experiments.studies.networks import residual_policy_kwargs
from experiments.studies.study import Evidence, Phase, Plan, Study

#: The paper's "learning rate 0.0001, learning rate decay 0.9999" (experiments.schedules).
PAPER_LEARNING_RATE = {"schedule": "exponential", "initial": 1e-4, "decay": 0.9999, "every": 80}
#: The training env settings in which ours differ from the paper's (the env's defaults are the paper's).
ENV_CHANGES = {"relative": "relative_positions", "shaping": "progress_reward", "conflict": "conflict_penalty"}
#: Each change from the paper's settings to ours: its name, and what it is.
CHANGES = {
    "relative": "relative positions",
    "shaping": "progress shaping",
    "conflict": "paper-scale conflict penalty",
    "plain": "plain hidden layers",
    "lr": "constant learning rate 3e-4",
}


def setting_name(model: str, changes: Sequence[str] | None) -> str:
    """``<model>-papersettings`` for the paper's settings, ``-papersettings-<change>`` with one of ours,
    and the paper study's ``<model>`` for ours (None)."""
    if changes is None:
        return model
    return f"{model}-papersettings" + "".join(f"-{change}" for change in changes)


def without_name(model: str, change: str) -> str:
    """``<model>-without-<change>``: our settings but the paper's for ``change``."""
    return f"{model}-without-{change}"


def without_spec(spec: TrainSpec, change: str) -> TrainSpec:
    """The paper study's run ``spec`` (our settings) with the paper's setting for ``change`` only."""
    if change not in CHANGES:
        raise ValueError(f"unknown change {change!r}; choose from {list(CHANGES)}")
    ablated = paper_spec(spec, [kept for kept in CHANGES if kept != change])
    name = without_name(spec.tags["model"], change)
    return dataclasses.replace(
        ablated,
        name=run_name(name, spec.seed),
        tags={**ablated.tags, "model": name, "setting": f"ours without {CHANGES[change]}"},
    )


def paper_spec(spec: TrainSpec, kept: Sequence[str] = ()) -> TrainSpec:
    """The paper study's run ``spec`` (our settings) with the paper's settings, except the changes ``kept``."""
    unknown = sorted(set(kept) - set(CHANGES))
    if unknown:
        raise ValueError(f"unknown changes {unknown}; choose from {list(CHANGES)}")
    yaml = load_settings("safedqn")
    missing = sorted(setting for change, setting in ENV_CHANGES.items() if setting not in yaml.env_kwargs)
    if missing:
        raise ValueError(f"hyperparams/safedqn.yml no longer sets {missing}: the ablation has nothing to change")
    env = {key: value for key, value in spec.env_kwargs.items() if key not in ENV_CHANGES.values()}
    env.update({ENV_CHANGES[change]: yaml.env_kwargs[ENV_CHANGES[change]] for change in kept if change in ENV_CHANGES})
    hyperparameters = dict(spec.hyperparameters)
    if "plain" not in kept:
        hyperparameters["policy_kwargs"] = residual_policy_kwargs(spec.algorithm, hyperparameters["policy_kwargs"])
    if "lr" not in kept:
        hyperparameters["learning_rate"] = PAPER_LEARNING_RATE
    model = spec.tags["model"]
    name = setting_name(model, kept)
    return dataclasses.replace(
        spec,
        name=run_name(name, spec.seed),
        env_kwargs=env,
        hyperparameters=hyperparameters,
        tags={**spec.tags, "model": name, "setting": _label(kept)},
    )


def _label(kept: Sequence[str] | None) -> str:
    if kept is None:
        return "ours"
    return "paper's settings" + "".join(f" + {CHANGES[change]}" for change in kept)


def study_specs(
    seeds: Sequence[int],
    budget: str | Budget = "paper",
    changes: Sequence[str] = tuple(CHANGES),
    without: Sequence[str] = (),
) -> list[TrainSpec]:
    """Our settings (the paper study's runs), the paper's, and the paper's with each one change, per model and seed;
    then ours without each change in ``without``."""
    ours = training_specs(budget_of(budget, seeds), models=X_MODELS, k_curves=False)
    specs = list(ours)
    for kept in [(), *((change,) for change in changes)]:
        specs += [paper_spec(spec, kept) for spec in ours]
    for change in without:
        specs += [without_spec(spec, change) for spec in ours]
    return specs


def finished_settings(specs: Sequence[TrainSpec], runs: Container[str]) -> tuple[list[str], list[str]]:
    """The settings (models) of ``specs`` in their order, and those whose runs have finished on every seed."""
    seeds = sorted({spec.seed for spec in specs})
    settings = list(dict.fromkeys(spec.tags["model"] for spec in specs))
    return settings, [m for m in settings if all(run_name(m, s) in runs for s in seeds)]


def compared_models(done: Sequence[str], model: str) -> list[str]:
    """The finished settings of ``model`` (its own first): compared when there is more than it."""
    return [m for m in done if m == model or m.startswith((f"{model}-papersettings", f"{model}-without-"))]


def markdown(output: Mapping[str, Any], name: str) -> str:
    """The study's Markdown: the settings, the command that regenerates it, and each model's comparison."""
    settings, seeds, scenarios = output["settings"], output["seeds"], output["scenarios"]
    changes = [c for c in CHANGES if any(setting_name(m, (c,)) in settings for m in X_MODELS)]
    without = [c for c in CHANGES if any(without_name(m, c) in settings for m in X_MODELS)]
    command = " ".join(
        [
            "python -m experiments.paper_settings --seeds",
            *map(str, seeds),
            "--changes",
            *changes,
            *(["--without", *without] if without else []),
            *(["--name", name] if name != "paper_settings" else []),
        ]
    )
    lines = [
        "# The paper's training settings, and one change at a time to ours",
        "",
        f"{output['timesteps']} transitions per run, seeds {seeds}, selected checkpoints, {scenarios['n']} paired "
        f"{scenarios['n_routes']}-route scenarios. Settings: "
        + "; ".join(f"`{m}`: {label}" for m, label in settings.items())
        + ". Each model is compared with its version with our settings (rliable, across seeds). "
        f"Regenerate with `{command}`.",
        "",
        *([f"Not finished on every seed yet: {output['not_finished']}.", ""] if output["not_finished"] else []),
    ]
    return markdown_document(lines, output["comparisons"])


class PaperSettingsStudy(Study):
    __doc__ = __doc__
    name = "paper_settings"
    results = os.path.join("results", "paper")
    seeds = (0, 1)

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        add_budget_argument(parser, "paper")
        parser.add_argument(
            "--changes",
            nargs="*",
            choices=list(CHANGES),
            default=list(CHANGES),
            help="the paper's settings with one of ours each (default: all five)",
        )
        parser.add_argument(
            "--without",
            nargs="*",
            choices=list(CHANGES),
            default=[],
            help="our settings with the paper's for one of these each",
        )
        add_reps_argument(parser)
        parser.add_argument("--name", default="paper_settings", help="output file stem in --results (<name>.json, <name>.md)")
        add_scenarios_argument(parser)

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        return study_specs(args.seeds, args.budget, args.changes, args.without)

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        specs = self.training_specs(args)
        _, done = finished_settings(specs, runs)
        for model in X_MODELS:
            mine = compared_models(done, model)
            if model in mine and len(mine) > 1:
                chosen = comparison_runs(runs.values(), mine, seeds=sorted({s.seed for s in specs}))
                yield Phase(model, comparison_specs(chosen, mine, scenarios_of(args), ("selected",)))

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (f"{args.name}.json",)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        specs = self.training_specs(args)
        settings, done = finished_settings(specs, evidence.runs)
        output: dict[str, Any] = {
            "scenarios": dataclasses.asdict(scenarios_of(args)),
            "seeds": sorted({spec.seed for spec in specs}),
            "timesteps": sorted({s.timesteps for s in specs}),
            "settings": {m: next(s.tags.get("setting", "ours") for s in specs if s.tags["model"] == m) for m in settings},
            "not_finished": [m for m in settings if m not in done],
            "comparisons": {},
        }
        for model in X_MODELS:
            mine = compared_models(done, model)
            if model in mine and len(mine) > 1:
                compared = compare_evaluations(evidence.phase(model), mine, model, ("selected",), reps=args.reps)
                output["comparisons"][model] = compared["comparisons"]["selected"]
        return {f"{args.name}.json": output}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {f"{args.name}.md": markdown(outputs[f"{args.name}.json"], args.name)}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        runs = {record["name"] for record in ResultsLayout(results).run_records()}
        _, done = finished_settings(self.training_specs(args), runs)
        paper_models = tuple(setting_name(m, ()) for m in X_MODELS if setting_name(m, ()) in done)
        path = figure_learning_curves(results, (*paper_models, *X_MODELS), f"{args.name}_curves.png")
        return [] if path is None else [path]


STUDY = PaperSettingsStudy()
