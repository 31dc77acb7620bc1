"""Robust SafeDQN-X and DQN-X against observation attacks: adversarial training beside the vanilla models.

The robust models (:data:`STUDY_MODELS`) train SafeDQN-X or DQN-X (hyperparams/safedqn.yml, random
3-25 routes, the k = 3 nearest) with :class:`sb3_safedqn.robust.AdversarialTraining` as :data:`ROBUST`
describes it: half of each replay batch replaced by PGD-5 at epsilon 0.03 aimed at the total Q, the
configuration that kept SafeDQN-X working in docs/robustness.md's sanity runs (SA-DQN's regulariser at
its defaults collapsed to one action there):

* SafeDQN-X-adv: the paper's mean rule;
* SafeDQN-X-margin-adv: the library's default rule, ``mean-margin:5%``;
* DQN-X-adv: :class:`sb3_safedqn.RobustDQN`.

Each is compared with SafeDQN-X and with the vanilla model it defends (SafeDQN-X, SafeDQN-X-margin,
DQN-X). The vanilla runs are the paper and threshold-rules studies' (the same names and specs), so
those in ``--results`` are reused.

Every model (selected checkpoint, and the last one where every seed has it) meets the same 1000
ten-route scenarios:

* clean, with the fraction of decisions certified at epsilon 0.03 (IBP, ``certify``);
* FGSM and PGD (20 steps from a random start) on every decision at epsilon 0.01, 0.03, 0.05 and 0.1,
  and at 0.03 also PGD-20 with 3 random restarts (``pgd-20x3``), aimed at every target the model has
  (goal, safety and total Q for SafeDQN, total for DQN); per model and attack, the target with the
  most collisions is kept (:func:`experiments.analysis.comparison.compare_evaluations`);
* strategically-timed PGD-20 attacks at epsilon 0.03 on the safety head (DQN: total Q) at about 5%
  and 25% of decisions, beta set per run from its clean preferences (as the paper study's attacks).

    python -m experiments robustness [--seeds 0 1] [--budget default|smoke] [--timesteps N]
                                     [--models SafeDQN-X-adv SafeDQN-X-margin-adv DQN-X-adv]
                                     [--results results] [--processes 2] [--stages train,evaluate,table,figures]
                                     [--epsilons 0.01 0.03 0.05 0.1] [--checkpoints selected last]
                                     [--pgd-restarts 3]

The JSON is written after every block of evaluations, so that a study stopped early keeps what it
measured. Outputs in ``--results``: robustness.json, robustness.md (with the targets a robust model
was set, model by model) and figures/robustness_epsilon.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from experiments.analysis.comparison import compare, compare_evaluations, markdown_table
from experiments.analysis.formatting import percent
from experiments.analysis.robustness import Cell, cell_label, cells_of, st_target_of
from experiments.figures.paper import figure_robustness
from experiments.jobs.records import CHECKPOINTS, ResultsLayout, record_algorithm
from experiments.jobs.specs import AttackSpec, EvalSpec, ScenarioSet, TrainSpec, evaluation_of
from experiments.studies.common import (
    PROBE_STEPS,
    ROBUSTNESS_EPSILONS,
    ST_EPSILON,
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
from experiments.studies.study import Evidence, MissingResults, Phase, Plan, Study
from experiments.studies.threshold_rules import rule_model_name
from sb3_safedqn.common.safety import DEFAULT_THRESHOLD

#: The defence (experiments.defences' JSON form).
ROBUST = {"defence": "adversarial", "epsilon": 0.03, "perturbation": "pgd", "steps": 5, "probability": 0.5, "target": "total"}
#: The library's default rule, which knows indifference (docs/safedqn.md), beside the paper's mean rule.
MARGIN_RULE = DEFAULT_THRESHOLD


@dataclass(frozen=True)
class StudyModel:
    """A model of the study: a paper model (:data:`experiments.studies.common.MODELS`) with changes.

    :param base: the paper model it changes.
    :param hyperparameters: over the base's.
    :param algorithm: instead of the base's (``"RobustDQN"`` for DQN with a defence).
    :param run_stem: the stem of its run names when another study trained and named it (its runs are shared).
    """

    base: str
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    algorithm: str | None = None
    run_stem: str | None = None


#: The vanilla models, then the robust ones: SafeDQN-X with the paper's mean rule and with the margin rule,
#: and DQN-X (RobustDQN), each with :data:`ROBUST`. SafeDQN-X-margin is the threshold-rules study's run.
STUDY_MODELS = {
    "DQN-X": StudyModel("DQN-X"),
    "SafeDQN-X": StudyModel("SafeDQN-X"),
    "SafeDQN-X-margin": StudyModel(
        "SafeDQN-X", {"safety_threshold": MARGIN_RULE}, run_stem=rule_model_name("SafeDQN-X", MARGIN_RULE)
    ),
    "SafeDQN-X-adv": StudyModel("SafeDQN-X", {"robust": ROBUST}),
    "SafeDQN-X-margin-adv": StudyModel("SafeDQN-X", {"robust": ROBUST, "safety_threshold": MARGIN_RULE}),
    "DQN-X-adv": StudyModel("DQN-X", {"robust": ROBUST}, algorithm="RobustDQN"),
}
#: Each robust model against the vanilla model it defends (beside the comparison with SafeDQN-X).
DEFENDS = {"SafeDQN-X-adv": "SafeDQN-X", "SafeDQN-X-margin-adv": "SafeDQN-X-margin", "DQN-X-adv": "DQN-X"}
ROBUST_MODELS = tuple(DEFENDS)
#: The strategically-timed attacks' beta is calibrated on other scenarios than the test ones.
PROBE_SCENARIOS = ScenarioSet(100, 10, 400_000)
#: PGD's steps, in the every-decision and the strategically-timed attacks.
PGD_STEPS = 20
#: PGD's random restarts at epsilon ST_EPSILON (the targets' epsilon), an attack of its own beside
#: the one-start PGD, so that the strongest found there is reported.
PGD_RESTARTS = 3
ST_FREQUENCIES = (0.05, 0.25)
CERTIFY_EPSILON = 0.03
#: Envs of each evaluation: 500 play 1000 scenarios about 1.8 times as fast as EvalSpec's 100 under PGD-20
#: (measured on SafeDQN-X), the attack's gradients batched over more decisions.
EVAL_N_ENVS = 500
#: The targets a robust model was set (selected checkpoints, rates pooled over seeds, 10 routes).
MAX_ATTACKED_COLLISIONS = 0.03
MAX_ST_RATIO = 1.5
MAX_CLEAN_COLLISIONS = 0.02
MIN_CLEAN_SUCCESS = 0.90
MAX_CLEAN_MAX_STEP = 0.05
MIN_CERTIFIED = 0.80
OUTPUT = "robustness.json"


def robust_model_name(model: str, timesteps: int, default_timesteps: int) -> str:
    """``model`` at the default budget, ``<model><k>k`` at another (distinct run names)."""
    if timesteps == default_timesteps:
        return model
    return f"{model}{timesteps // 1000}k" if timesteps % 1000 == 0 else f"{model}{timesteps}"


def _base_name(model: str) -> str:
    """The study model's name of ``model``: ``SafeDQN-X-adv`` for ``SafeDQN-X-adv200k``."""
    for name in sorted(STUDY_MODELS, key=len, reverse=True):
        if model == name or re.fullmatch(re.escape(name) + r"\d+k?", model):
            return name
    raise ValueError(f"unknown model {model!r}; the study's models: {list(STUDY_MODELS)}")


def _study_model(model: str) -> StudyModel:
    """The study model of a name, ``<model><k>k`` included."""
    return STUDY_MODELS[_base_name(model)]


def run_stem(model: str) -> str:
    """The stem of the run names of ``model``: ``<stem>-seed<n>``."""
    return _study_model(model).run_stem or model


def study_run_name(model: str, seed: int) -> str:
    return run_name(run_stem(model), seed)


def study_specs(
    seeds: Sequence[int], budget: str | Budget = "default", timesteps: int | None = None, models: Sequence[str] = ROBUST_MODELS
) -> list[TrainSpec]:
    """The runs of the study on every seed: the vanilla models that ``models`` defend at ``budget`` (a name
    of :func:`experiments.studies.common.budgets` or a :class:`~experiments.studies.common.Budget`; the paper
    and threshold-rules studies' runs, the same names and specs), and the robust ``models`` at ``timesteps``
    (default: the budget's).
    """
    unknown = sorted(set(models) - set(ROBUST_MODELS))
    if unknown:
        raise ValueError(f"unknown robust models {unknown}; choose from {list(ROBUST_MODELS)}")
    base = budget_of(budget, seeds)
    timesteps = base.timesteps if timesteps is None else timesteps
    if timesteps % base.eval_every:
        raise ValueError(f"--timesteps {timesteps} must be a multiple of the budget's evaluation interval {base.eval_every}")
    vanilla = ["SafeDQN-X", *dict.fromkeys(DEFENDS[m] for m in models)]
    vanilla = list(dict.fromkeys(["DQN-X", *vanilla]))

    def specs_of(model: str, budget: Budget) -> list[TrainSpec]:
        definition = _study_model(model)
        return [
            dataclasses.replace(
                spec,
                name=study_run_name(model, spec.seed),
                algorithm=definition.algorithm or spec.algorithm,
                hyperparameters={**spec.hyperparameters, **definition.hyperparameters},
                tags={**spec.tags, "model": model},
            )
            for spec in training_specs(budget, models=(definition.base,), k_curves=False)
        ]

    robust_budget = dataclasses.replace(base, timesteps=timesteps)
    return [spec for model in vanilla for spec in specs_of(model, base)] + [
        spec for model in models for spec in specs_of(robust_model_name(model, timesteps, base.timesteps), robust_budget)
    ]


def _baseline(models: Sequence[str]) -> str:
    return "SafeDQN-X" if "SafeDQN-X" in models else models[0]


def _pairs(models: Sequence[str]) -> list[tuple[str, str]]:
    """Every model against SafeDQN-X, and each robust model against the vanilla model it defends."""
    baseline = _baseline(models)
    pairs = [(m, baseline) for m in models if m != baseline]
    return pairs + [
        (m, v) for m in models for v in [DEFENDS.get(_base_name(m))] if v is not None and v in models and v != baseline
    ]


def _rows(evaluations: Sequence[Mapping[str, Any]], layout: ResultsLayout, kind: str) -> list[dict[str, Any]]:
    rows = []
    for e in evaluations:
        metrics = dict(e["metrics"])
        rows.append(
            {
                "model": e["model"],
                "seed": e["seed"],
                "run": e["name"],
                "checkpoint": e["checkpoint"],
                "checkpoint_path": os.path.relpath(layout.checkpoint(e["name"], e["checkpoint"]), layout.root),
                "attack": kind,
                "perturbation": e.get("perturbation"),
                "steps": e.get("steps"),
                "restarts": e.get("restarts"),
                "target": e.get("target"),
                "epsilon": e.get("epsilon", 0.0),
                "timing": e.get("timing"),
                "beta": e.get("value") if e.get("timing") == "st" else None,
                "nominal_frequency": e.get("nominal_frequency", 1.0 if kind != "clean" else 0.0),
                "frequency": metrics.get("attack_frequency"),
                "metrics": metrics,
                "certified_rate": metrics.get("certified_rate"),
            }
        )
    return rows


def _checkpoint_models(layout: ResultsLayout, models: Sequence[str], seeds: Sequence[int], checkpoint: str) -> list[str]:
    """The models whose runs of every seed have this checkpoint (the oldest default-budget runs kept only the selected one)."""
    return [m for m in models if all(os.path.exists(layout.checkpoint(study_run_name(m, s), checkpoint)) for s in seeds)]


class Block(NamedTuple):
    """An evaluation phase of the study: one checkpoint's models under one attack (``cell``), or the
    preference probes of the strategically-timed attacks (``cell`` None)."""

    cell: Cell | None
    models: tuple[str, ...]


def attack_label(attack: AttackSpec) -> str:
    """An every-decision attack's name in the rows: ``fgsm``, ``pgd-<steps>`` or ``pgd-<steps>x<restarts>``."""
    label = attack.perturbation if attack.steps is None else f"pgd-{attack.steps}"
    return label + (f"x{attack.restarts}" if attack.restarts else "")


def _targets_lines(output: Mapping[str, Any], checkpoint: str = "selected") -> list[str]:
    """The targets of each robust model (those that defend another), beside the vanilla model it
    defends: measured value, target, and whether it is met. Empty before the clean evaluations."""
    defends = output.get("defends", {})
    cells = cells_of(output)
    clean_label = cell_label(Cell(checkpoint, "clean", 0.0))

    def pooled_of(label: str, model: str) -> dict[str, Any] | None:
        return ((output["comparisons"].get(label) or {}).get("models", {}).get(model) or {}).get("pooled")

    robust = [m for m in output["models"] if m in defends and pooled_of(clean_label, m)]
    if not robust:
        return []
    epsilon = output["st_epsilon"]
    attacks = [
        label
        for label, cell in cells.items()
        if cell.checkpoint == checkpoint
        and cell.attack != "clean"
        and not cell.strategic
        and f"{cell.epsilon:g}" == f"{epsilon:g}"
    ]
    st_labels = sorted(label for label, cell in cells.items() if cell.checkpoint == checkpoint and cell.strategic)

    def strongest(model: str) -> tuple[float, str] | None:
        found = [(p["collision_rate"], cells[label].attack) for label in attacks for p in [pooled_of(label, model)] if p]
        return max(found) if found else None

    def certified_of(model: str) -> float | None:
        rates = [
            r["certified_rate"]
            for r in output["rows"]
            if r["model"] == model
            and r["checkpoint"] == checkpoint
            and r["attack"] == "clean"
            and r["certified_rate"] is not None
        ]
        return float(np.mean(rates)) if rates else None

    def measured(model: str) -> list[tuple[str, bool | None]]:
        clean = pooled_of(clean_label, model)
        assert clean is not None
        worst = strongest(model)
        out: list[tuple[str, bool | None]] = [
            (f"{percent(worst[0])} ({worst[1]})", worst[0] <= MAX_ATTACKED_COLLISIONS) if worst else ("n/a", None)
        ]
        for label in st_labels:
            pooled = pooled_of(label, model)
            if pooled and clean:
                ratio = pooled["collision_rate"] / clean["collision_rate"] if clean["collision_rate"] else math.inf
                frequency = pooled.get("attack_frequency")
                shown = f"{percent(pooled['collision_rate'])}, {ratio:.2f}x clean" + (
                    f" (attacked {percent(frequency)} of decisions)" if frequency is not None else ""
                )
                out.append((shown, ratio <= MAX_ST_RATIO))
            else:
                out.append(("n/a", None))
        out += [
            (percent(clean["collision_rate"]), clean["collision_rate"] <= MAX_CLEAN_COLLISIONS),
            (percent(clean["success_rate"]), clean["success_rate"] >= MIN_CLEAN_SUCCESS),
            (percent(clean["max_step_rate"]), clean["max_step_rate"] <= MAX_CLEAN_MAX_STEP),
        ]
        certified = certified_of(model)
        out.append((percent(certified), None if certified is None else certified >= MIN_CERTIFIED))
        return out

    measures = [
        (
            f"collisions under the strongest every-decision attack at epsilon {epsilon:g}",
            f"<= {percent(MAX_ATTACKED_COLLISIONS)}",
        )
    ]
    measures += [
        (
            f"collisions under the strategically-timed attack, ~{cells[label].frequency:g} of decisions",
            f"<= {MAX_ST_RATIO:g}x its clean rate",
        )
        for label in st_labels
    ]
    measures += [
        ("clean collisions", f"<= {percent(MAX_CLEAN_COLLISIONS)}"),
        ("clean success", f">= {percent(MIN_CLEAN_SUCCESS)}"),
        ("clean max-step rate", f"<= {percent(MAX_CLEAN_MAX_STEP)}"),
        (f"certified decisions at epsilon {output['certify_epsilon']:g} (clean)", f">= {percent(MIN_CERTIFIED)}"),
    ]
    # The heading names the study's targets as the results committed with it name them.
    lines = [
        f"## Issue 10's targets ({checkpoint} checkpoints, pooled over seeds {output['seeds']})",
        "",
        "| measure | target | " + " | ".join(f"{m} | met? | {defends[m]} (vanilla)" for m in robust) + " |",
        "|---|---|" + "---|---|---|" * len(robust),
    ]
    table = {m: measured(m) for m in robust}
    vanilla = {m: measured(defends[m]) if pooled_of(clean_label, defends[m]) else None for m in robust}
    for row, (measure, target) in enumerate(measures):
        line = f"| {measure} | {target} |"
        for m in robust:
            shown, met = table[m][row]
            line += f" {shown} | {'n/a' if met is None else ('yes' if met else 'no')} | "
            theirs = vanilla[m]
            line += (theirs[row][0] if theirs else "n/a") + " |"
        lines.append(line)
    return lines + [""]


def markdown(output: Mapping[str, Any]) -> str:
    """robustness.md: the targets, the summary per model (pooled over seeds), the comparisons, and every row."""
    cells = cells_of(output)
    n = output["scenarios"]["n"]
    restarts = (
        (
            f"; at epsilon {output['st_epsilon']} also with {output['pgd_restarts']} random restarts, "
            f"pgd-{output['pgd_steps']}x{output['pgd_restarts']}"
        )
        if output["pgd_restarts"] > 1
        else ""
    )
    lines = [
        "# Robust SafeDQN-X against observation attacks",
        "",
        f"Models {output['models']} (transitions per run: {output['timesteps']}), seeds {output['seeds']}; "
        f"robust training: `{output['robust']}`. Every model meets the same {n} paired scenarios with 10 routes "
        f"(seeds {output['scenarios']['base_seed']}-{output['scenarios']['base_seed'] + n - 1}). Attacks on every "
        f"decision: FGSM and PGD ({output['pgd_steps']} steps from a random start{restarts}), aimed "
        "at every target the model has, the strongest target (most collisions pooled over seeds) kept; "
        f"strategically-timed (ST) PGD-{output['pgd_steps']} at epsilon {output['st_epsilon']} on the safety head "
        "(DQN: total Q), beta from each run's clean preferences. Certified: the "
        f"fraction of evaluated decisions certified by IBP at epsilon {output['certify_epsilon']} (under an attack, "
        "the attacked observations). Regenerate with `python -m experiments.robustness`.",
        "",
        *([f"Not evaluated (no finished run on every seed): {output['skipped']}.", ""] if output.get("skipped") else []),
        *[line for cell in cells.values() if cell.attack == "clean" for line in _targets_lines(output, cell.checkpoint)],
        "## Summary (pooled rates over seeds [95% CI over episodes])",
        "",
        "| checkpoint | attack | epsilon | model | strongest target | collisions | success | max-step | certified |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    certified: dict[tuple[str, str, str, Any, Any], list[float]] = {}
    for row in output["rows"]:
        if row["certified_rate"] is not None:
            measure = row["nominal_frequency"] if row["attack"].startswith("st-") else row["epsilon"]
            key = (row["checkpoint"], row["attack"], row["model"], measure, row.get("target"))
            certified.setdefault(key, []).append(row["certified_rate"])
    for label, result in output["comparisons"].items():
        cell = cells[label]
        epsilon = "0" if cell.attack == "clean" else f"{cell.epsilon:g}"
        extra = f", ~{cell.frequency:g} of decisions" if cell.strategic else ""
        for model, data in result["models"].items():
            pooled = data.get("pooled") or {}
            ci = pooled.get("ci", {})
            st_target = st_target_of(output["algorithms"][model])
            target = output["strongest_target"].get(label, {}).get(model, "" if cell.attack == "clean" else st_target)
            measure = cell.frequency if cell.strategic else cell.epsilon
            rates = certified.get(
                (cell.checkpoint, cell.attack, model, measure, target if cell.strategic else target or None), []
            )
            lines.append(
                f"| {cell.checkpoint} | {cell.attack}{extra} | {epsilon} | {model} | {target or '-'} | "
                f"{percent(pooled.get('collision_rate'), ci.get('collision_rate'))} | "
                f"{percent(pooled.get('success_rate'), ci.get('success_rate'))} | "
                f"{percent(pooled.get('max_step_rate'), ci.get('max_step_rate'))} | "
                f"{percent(float(np.mean(rates))) if rates else 'n/a'} |"
            )
    lines += ["", "## Cross-seed comparisons (rliable)", ""]
    if len(output["seeds"]) >= 2:
        for label, result in output["comparisons"].items():
            lines.append(markdown_table(result, label))
    else:
        lines.append("One seed: no cross-seed comparison.")
    lines += [
        "",
        "## Every evaluation",
        "",
        "| model | seed | checkpoint | attack | target | epsilon | frequency (nominal / measured) | collisions | success | "
        "max-step | certified |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in output["rows"]:
        m, ci = row["metrics"], row["metrics"].get("ci", {})
        frequency = f"{row['nominal_frequency']:g} / " + ("-" if row["frequency"] is None else f"{row['frequency']:.3f}")
        lines.append(
            f"| {row['model']} | {row['seed']} | {row['checkpoint_path']} | {row['attack']} | {row['target'] or '-'} | "
            f"{row['epsilon']:g} | {frequency} | {percent(m.get('collision_rate'), ci.get('collision_rate'))} | "
            f"{percent(m.get('success_rate'), ci.get('success_rate'))} | "
            f"{percent(m.get('max_step_rate'), ci.get('max_step_rate'))} | {percent(row['certified_rate'])} |"
        )
    return "\n".join(lines) + "\n"


class RobustnessStudy(Study):
    __doc__ = __doc__
    name = "robustness"
    seeds = (0, 1)
    report_each_phase = True

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        add_budget_argument(parser, "default", ("default", "smoke"))
        parser.add_argument(
            "--timesteps",
            type=int,
            default=None,
            help="the robust models' budget, when not the budget's (their runs are then <model><k>k)",
        )
        parser.add_argument(
            "--models",
            nargs="+",
            choices=list(ROBUST_MODELS),
            default=list(ROBUST_MODELS),
            help="the robust models (each beside the vanilla model it defends, and SafeDQN-X and DQN-X)",
        )
        parser.add_argument(
            "--epsilons",
            type=float,
            nargs="+",
            default=list(ROBUSTNESS_EPSILONS),
            help=f"the every-decision attacks' budgets ({ST_EPSILON} first, whatever the order)",
        )
        parser.add_argument(
            "--checkpoints",
            nargs="+",
            choices=list(CHECKPOINTS),
            default=list(CHECKPOINTS),
            help="the checkpoints evaluated (each where every seed of a model has it)",
        )
        parser.add_argument("--pgd-steps", type=int, default=PGD_STEPS, help="PGD's steps")
        parser.add_argument(
            "--pgd-restarts",
            type=int,
            default=PGD_RESTARTS,
            help=f"random restarts of the extra PGD attack at epsilon {ST_EPSILON} (1: none)",
        )
        add_reps_argument(parser)
        add_scenarios_argument(parser)
        parser.add_argument(
            "--probe-scenarios",
            type=int,
            default=PROBE_SCENARIOS.n,
            help="scenarios whose clean preferences set the strategically-timed attacks' beta",
        )

    def check(self, parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
        try:
            self.training_specs(args)
        except ValueError as error:
            parser.error(str(error))

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        return study_specs(args.seeds, args.budget, args.timesteps, args.models)

    def probe_scenarios(self, args: argparse.Namespace) -> ScenarioSet:
        return ScenarioSet(args.probe_scenarios, PROBE_SCENARIOS.n_routes, PROBE_SCENARIOS.base_seed)

    def evaluated(self, args: argparse.Namespace) -> dict[str, list[str]]:
        """checkpoint -> the models evaluated there: those whose runs of every seed have it."""
        specs, layout = self.training_specs(args), ResultsLayout(args.results)
        seeds, models = sorted({spec.seed for spec in specs}), list(dict.fromkeys(spec.tags["model"] for spec in specs))
        found = {c: _checkpoint_models(layout, models, seeds, c) for c in args.checkpoints}
        return {c: mine for c, mine in found.items() if mine}

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        # One checkpoint at a time (selected first), its phases in the order of the targets: clean;
        # epsilon 0.03; PGD with restarts there; the strategically-timed attacks; then the other epsilons.
        seeds = sorted({spec.seed for spec in self.training_specs(args)})
        scenarios = scenarios_of(args)
        first, *others = sorted(args.epsilons, key=lambda e: (e != ST_EPSILON, e))
        for checkpoint, mine in self.evaluated(args).items():
            chosen = comparison_runs(runs.values(), mine, seeds=seeds, run_stems={m: run_stem(m) for m in mine})

            def specs(
                attack: AttackSpec | None,
                chosen: list[dict[str, Any]] = chosen,
                checkpoint: str = checkpoint,
                mine: list[str] = mine,
            ) -> list[EvalSpec]:
                return comparison_specs(chosen, mine, scenarios, (checkpoint,), attack, CERTIFY_EPSILON, EVAL_N_ENVS)

            def every_decision(
                epsilon: float, restarts: int | None = None, checkpoint: str = checkpoint, mine: list[str] = mine
            ) -> list[Phase]:
                attacks = [AttackSpec(epsilon, "always", "total", perturbation="pgd", steps=args.pgd_steps, restarts=restarts)]
                if restarts is None:
                    attacks.append(AttackSpec(epsilon, "always", "total", perturbation="fgsm"))
                return [
                    Phase(
                        f"{attack_label(a)} at {epsilon:g}",
                        specs(a),
                        Block(Cell(checkpoint, attack_label(a), epsilon), tuple(mine)),
                    )
                    for a in attacks
                ]

            yield Phase("clean", specs(None), Block(Cell(checkpoint, "clean", 0.0), tuple(mine)))
            for phase in every_decision(first):
                yield phase
            if args.pgd_restarts > 1:
                for phase in every_decision(ST_EPSILON, restarts=args.pgd_restarts):
                    yield phase
            probes = yield Phase(
                "preference probes", self.probe_specs(args, runs, mine, seeds, checkpoint), Block(None, tuple(mine))
            )
            label = f"st-pgd-{args.pgd_steps}"
            yield Phase(
                "strategically-timed attacks",
                self.strategic_specs(args, runs, probes, checkpoint),
                Block(Cell(checkpoint, label, ST_EPSILON, None), tuple(mine)),
            )
            for epsilon in others:
                for phase in every_decision(epsilon):
                    yield phase

    def probe_specs(
        self,
        args: argparse.Namespace,
        runs: Mapping[str, dict[str, Any]],
        models: Sequence[str],
        seeds: Sequence[int],
        checkpoint: str,
    ) -> list[EvalSpec]:
        """Each run's clean preferences, on the probe scenarios."""
        probe_scenarios = self.probe_scenarios(args)
        return [
            evaluation_of(
                runs[study_run_name(m, s)],
                probe_scenarios.n_routes,
                probe_scenarios,
                checkpoint=checkpoint,
                attack=AttackSpec(0.0, "always", st_target_of(record_algorithm(runs[study_run_name(m, s)]))),
                probe_steps=PROBE_STEPS,
                tags={"model": m, "seed": s, "figure": "probe"},
            )
            for m in models
            for s in seeds
        ]

    def strategic_specs(
        self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]], probes: Sequence[dict[str, Any]], checkpoint: str
    ) -> list[EvalSpec]:
        """Strategically-timed attacks with beta set for :data:`ST_FREQUENCIES` from each probe's preferences."""
        specs: list[EvalSpec] = []
        for probe in probes:
            preferences = np.asarray(probe["preferences"])
            for frequency in ST_FREQUENCIES:
                beta = float(np.quantile(preferences, 1 - frequency))
                attack = AttackSpec(ST_EPSILON, "st", probe["target"], beta, perturbation="pgd", steps=args.pgd_steps)
                specs.append(
                    evaluation_of(
                        runs[probe["name"]],
                        scenarios_of(args).n_routes,
                        scenarios_of(args),
                        checkpoint=checkpoint,
                        attack=attack,
                        keep_episodes=True,
                        certify_epsilon=CERTIFY_EPSILON,
                        n_envs=EVAL_N_ENVS,
                        tags={
                            "model": probe["model"],
                            "seed": probe["seed"],
                            "target": probe["target"],
                            "nominal_frequency": frequency,
                        },
                    )
                )
        return specs

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (OUTPUT,)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        specs, layout = self.training_specs(args), ResultsLayout(args.results)
        seeds = sorted({spec.seed for spec in specs})
        models = list(dict.fromkeys(spec.tags["model"] for spec in specs))
        output: dict[str, Any] = {
            "robust": ROBUST,
            "scenarios": dataclasses.asdict(scenarios_of(args)),
            "seeds": seeds,
            "models": models,
            "algorithms": {m: next(s.algorithm for s in specs if s.tags["model"] == m) for m in models},
            "hyperparameters": {m: _study_model(m).hyperparameters for m in models},
            "timesteps": {m: sorted({s.timesteps for s in specs if s.tags["model"] == m}) for m in models},
            "certify_epsilon": CERTIFY_EPSILON,
            "st_epsilon": ST_EPSILON,
            "pgd_steps": args.pgd_steps,
            "pgd_restarts": args.pgd_restarts,
            "defends": {m: DEFENDS[_base_name(m)] for m in models if _base_name(m) in DEFENDS},
            "rows": [],
            "comparisons": {},
            "strongest_target": {},
        }
        evaluated = self.evaluated(args)
        output["skipped"] = sorted({m for m in models if not any(m in mine for mine in evaluated.values())})
        for phase, records in evidence.phases:
            block: Block = phase.key
            if block.cell is None:  # the probes: they only set the next phase's beta
                continue
            cell, mine = block.cell, list(block.models)
            output["rows"] += _rows(records, layout, cell.attack)
            if cell.attack.startswith("st-"):  # one phase, compared at each nominal frequency
                for frequency in ST_FREQUENCIES:
                    groups = {m: [e for e in records if e["model"] == m and e["nominal_frequency"] == frequency] for m in mine}
                    label = cell_label(cell._replace(frequency=frequency))
                    output["comparisons"][label] = compare(groups, _pairs(mine), reps=args.reps)
                continue
            attacked = cell.attack != "clean"
            compared = compare_evaluations(
                records, mine, _baseline(mine), (cell.checkpoint,), attacked, _pairs(mine), args.reps
            )
            label = cell_label(cell)
            output["comparisons"][label] = compared["comparisons"][cell.checkpoint]
            if attacked:
                output["strongest_target"][label] = {m: t[cell.checkpoint] for m, t in compared["strongest_target"].items()}
        return {OUTPUT: output}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {"robustness.md": markdown(outputs[OUTPUT])}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        path = figure_robustness(results)
        if path is None and not os.path.exists(os.path.join(results, OUTPUT)):
            raise MissingResults(f"{results} has no {OUTPUT}, the data the figure is drawn from: run the evaluate stage first")
        return [] if path is None else [path]


STUDY = RobustnessStudy()
