"""Robust SafeDQN-X and DQN-X against observation attacks: adversarial training beside the vanilla models (issue 10).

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
  most collisions is kept (:func:`experiments.comparison.evaluate_and_compare`);
* strategically-timed PGD-20 attacks at epsilon 0.03 on the safety head (DQN: total Q) at about 5%
  and 25% of decisions, beta set per run from its clean preferences (as :mod:`experiments.attack_plan`).

    python -m experiments.robustness [--seeds 0 1] [--budget default|smoke] [--timesteps N]
                                     [--models SafeDQN-X-adv SafeDQN-X-margin-adv DQN-X-adv]
                                     [--results results] [--processes 2] [--stages train,evaluate]
                                     [--epsilons 0.01 0.03 0.05 0.1] [--checkpoints selected last]
                                     [--pgd-restarts 3]

Outputs in ``--results``: robustness.json, robustness.md (with the issue's targets, model by model) and
figures/robustness_epsilon.png (:mod:`experiments.robustness_report`).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from experiments import comparison
from experiments.attack_plan import PROBE_STEPS
from experiments.cli import add_backend_arguments, backend_from_arguments, parse_stages
from experiments.paper import Budget, budgets, run_name, training_specs
from experiments.records import ResultsLayout, record_algorithm, write_json
from experiments.robustness_report import figure_epsilon, st_target_of, write_markdown
from experiments.runner import Backend
from experiments.specs import AttackSpec, EvalSpec, ScenarioSet, TrainSpec, evaluation_of
from experiments.threshold_rules import rule_model_name
from sb3_safedqn.common.safety import DEFAULT_THRESHOLD

#: The defence (experiments.defences' JSON form).
ROBUST = {"defence": "adversarial", "epsilon": 0.03, "perturbation": "pgd", "steps": 5, "probability": 0.5, "target": "total"}
#: The library's default rule, which knows indifference (docs/safedqn.md), beside the paper's mean rule.
MARGIN_RULE = DEFAULT_THRESHOLD


@dataclass(frozen=True)
class StudyModel:
    """A model of the study: a paper model (:data:`experiments.paper.MODELS`) with changes.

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
SCENARIOS = ScenarioSet(1000, 10, 200_000)
#: The strategically-timed attacks' beta is calibrated on other scenarios than the test ones.
PROBE_SCENARIOS = ScenarioSet(100, 10, 400_000)
EPSILONS = (0.01, 0.03, 0.05, 0.1)
#: PGD's steps, in the every-decision and the strategically-timed attacks.
PGD_STEPS = 20
#: PGD's random restarts at epsilon :data:`ST_EPSILON` (the targets' epsilon), an attack of its own beside
#: the one-start PGD, so that the strongest found there is reported.
PGD_RESTARTS = 3
ST_EPSILON = 0.03
ST_FREQUENCIES = (0.05, 0.25)
CERTIFY_EPSILON = 0.03
#: Envs of each evaluation: 500 play 1000 scenarios about 1.8 times as fast as EvalSpec's 100 under PGD-20
#: (measured on SafeDQN-X), the attack's gradients batched over more decisions.
EVAL_N_ENVS = 500
CHECKPOINTS = ("selected", "last")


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


def study_specs(seeds: Sequence[int], budget: str | Budget = "default", timesteps: int | None = None,
                models: Sequence[str] = ROBUST_MODELS) -> list[TrainSpec]:  # fmt: skip
    """The runs of the study on every seed: the vanilla models that ``models`` defend at ``budget`` (a name
    of :func:`experiments.paper.budgets` or a :class:`~experiments.paper.Budget`; the paper and threshold-rules
    studies' runs, the same names and specs), and the robust ``models`` at ``timesteps`` (default: the budget's).
    """
    unknown = sorted(set(models) - set(ROBUST_MODELS))
    if unknown:
        raise ValueError(f"unknown robust models {unknown}; choose from {list(ROBUST_MODELS)}")
    base = dataclasses.replace(budgets()[budget] if isinstance(budget, str) else budget, seeds=tuple(seeds))
    timesteps = base.timesteps if timesteps is None else timesteps
    if timesteps % base.eval_every:
        raise ValueError(f"--timesteps {timesteps} must be a multiple of the budget's evaluation interval {base.eval_every}")
    vanilla = ["SafeDQN-X", *dict.fromkeys(DEFENDS[m] for m in models)]
    vanilla = list(dict.fromkeys(["DQN-X", *vanilla]))

    def specs_of(model: str, budget: Budget) -> list[TrainSpec]:
        definition = _study_model(model)
        return [
            dataclasses.replace(
                spec, name=study_run_name(model, spec.seed), algorithm=definition.algorithm or spec.algorithm,
                hyperparameters={**spec.hyperparameters, **definition.hyperparameters}, tags={**spec.tags, "model": model},
            )  # fmt: skip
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
    return pairs + [(m, v) for m in models for v in [DEFENDS.get(_base_name(m))] if v in models and v != baseline]


def _rows(evaluations: Sequence[dict[str, Any]], layout: ResultsLayout, kind: str) -> list[dict[str, Any]]:
    rows = []
    for e in evaluations:
        metrics = dict(e["metrics"])
        rows.append({
            "model": e["model"], "seed": e["seed"], "run": e["name"], "checkpoint": e["checkpoint"],
            "checkpoint_path": os.path.relpath(layout.checkpoint(e["name"], e["checkpoint"]), layout.root),
            "attack": kind, "perturbation": e.get("perturbation"), "steps": e.get("steps"),
            "restarts": e.get("restarts"), "target": e.get("target"), "epsilon": e.get("epsilon", 0.0),
            "timing": e.get("timing"),
            "beta": e.get("value") if e.get("timing") == "st" else None,
            "nominal_frequency": e.get("nominal_frequency", 1.0 if kind != "clean" else 0.0),
            "frequency": metrics.get("attack_frequency"), "metrics": metrics,
            "certified_rate": metrics.get("certified_rate"),
        })  # fmt: skip
    return rows


def _checkpoint_models(layout: ResultsLayout, models: Sequence[str], seeds: Sequence[int], checkpoint: str) -> list[str]:
    """The models whose runs of every seed have this checkpoint (the oldest default-budget runs kept only the selected one)."""
    return [m for m in models if all(os.path.exists(layout.checkpoint(study_run_name(m, s), checkpoint)) for s in seeds)]


def _strategic(backend: Backend, results: str, models: Sequence[str], seeds: Sequence[int], checkpoint: str,
               scenarios: ScenarioSet, probe_scenarios: ScenarioSet, pgd_steps: int) -> list[dict[str, Any]]:  # fmt: skip
    """Probe each run's clean preferences, set beta for :data:`ST_FREQUENCIES`, and attack."""
    layout = ResultsLayout(results)
    runs = {r["name"]: r for r in layout.run_records()}
    probes = backend.run(
        [
            evaluation_of(
                runs[study_run_name(m, s)], probe_scenarios.n_routes, probe_scenarios, checkpoint=checkpoint,
                attack=AttackSpec(0.0, "always", st_target_of(record_algorithm(runs[study_run_name(m, s)]))),
                probe_steps=PROBE_STEPS,
                tags={"model": m, "seed": s, "figure": "probe"},
            )  # fmt: skip
            for m in models
            for s in seeds
        ],
        results,
        "preference probes",
    )
    specs: list[EvalSpec] = []
    for probe in probes:
        preferences = np.asarray(probe["preferences"])
        for frequency in ST_FREQUENCIES:
            beta = float(np.quantile(preferences, 1 - frequency))
            attack = AttackSpec(ST_EPSILON, "st", probe["target"], beta, perturbation="pgd", steps=pgd_steps)
            specs.append(
                evaluation_of(
                    runs[probe["name"]], scenarios.n_routes, scenarios, checkpoint=checkpoint, attack=attack,
                    keep_episodes=True, certify_epsilon=CERTIFY_EPSILON, n_envs=EVAL_N_ENVS,
                    tags={"model": probe["model"], "seed": probe["seed"], "target": probe["target"],
                          "nominal_frequency": frequency},
                )  # fmt: skip
            )
    return backend.run(specs, results, "strategically-timed attacks")


def run_study(specs: Sequence[TrainSpec], backend: Backend, results: str, stages: Sequence[str] = ("train", "evaluate"),
              epsilons: Sequence[float] = EPSILONS, scenarios: ScenarioSet = SCENARIOS,
              probe_scenarios: ScenarioSet = PROBE_SCENARIOS,
              checkpoints: Sequence[str] = CHECKPOINTS, pgd_steps: int = PGD_STEPS,
              pgd_restarts: int = PGD_RESTARTS, reps: int = 2000) -> dict[str, Any] | None:  # fmt: skip
    """Train the runs (``"train"``), then evaluate and compare them (``"evaluate"``), writing the outputs
    after each block of evaluations, so that an interrupted study leaves what it has measured.

    :param specs: :func:`study_specs`.
    :param backend: an :mod:`experiments.runner` backend (the evaluations are cached jobs).
    :param results: the results folder.
    :param stages: ``"train"``, ``"evaluate"``.
    :param epsilons: the every-decision attacks' budgets (0.03 first, whatever the order).
    :param scenarios: the test scenarios (default :data:`SCENARIOS`).
    :param probe_scenarios: the scenarios whose clean preferences set the strategically-timed attacks' beta.
    :param checkpoints: the checkpoints evaluated (each where every seed of a model has it).
    :param pgd_steps: PGD's steps (the tests' fewer).
    :param pgd_restarts: PGD's random restarts in the extra attack at epsilon :data:`ST_EPSILON` (1: no extra attack).
    :param reps: bootstrap resamples of rliable's cross-seed intervals.
    :return: the contents of robustness.json, or None without ``"evaluate"``.
    """
    if "train" in stages:
        backend.run(specs, results, "training")
    if "evaluate" not in stages:
        return None
    layout = ResultsLayout(results)
    seeds = sorted({spec.seed for spec in specs})
    models = list(dict.fromkeys(spec.tags["model"] for spec in specs))
    output: dict[str, Any] = {
        "robust": ROBUST, "scenarios": dataclasses.asdict(scenarios), "seeds": seeds, "models": models,
        "algorithms": {m: next(s.algorithm for s in specs if s.tags["model"] == m) for m in models},
        "hyperparameters": {m: _study_model(m).hyperparameters for m in models},
        "timesteps": {m: sorted({s.timesteps for s in specs if s.tags["model"] == m}) for m in models},
        "certify_epsilon": CERTIFY_EPSILON, "st_epsilon": ST_EPSILON, "pgd_steps": pgd_steps, "pgd_restarts": pgd_restarts,
        "defends": {m: DEFENDS[_base_name(m)] for m in models if _base_name(m) in DEFENDS},
        "rows": [], "comparisons": {}, "strongest_target": {},
    }  # fmt: skip

    def compare_kwargs(checkpoint: str, mine: Sequence[str]) -> dict[str, Any]:
        return {"models": mine, "baseline": _baseline(mine), "pairs": _pairs(mine),
                "run_stems": {m: run_stem(m) for m in mine}, "backend": backend, "scenarios": scenarios,
                "checkpoints": (checkpoint,), "seeds": seeds, "certify_epsilon": CERTIFY_EPSILON, "reps": reps,
                "n_envs": EVAL_N_ENVS}

    def save() -> None:
        figure_epsilon(output, layout)
        write_json(layout.output("robustness.json"), output)
        write_markdown(output, layout.output("robustness.md"))

    # One checkpoint at a time (selected first), its phases in the order of the targets: clean;
    # epsilon 0.03; PGD with restarts there; the strategically-timed attacks; then the other epsilons.
    # The outputs are written after each block, so a study stopped early leaves the most important
    # measurements.
    evaluated = {c: _checkpoint_models(layout, models, seeds, c) for c in checkpoints}
    evaluated = {c: mine for c, mine in evaluated.items() if mine}
    skipped = sorted({m for m in models if not any(m in mine for mine in evaluated.values())})
    if skipped:
        print(f"not evaluated (no finished run on every seed): {skipped}", flush=True)
    output["skipped"] = skipped

    def every_decision(checkpoint: str, mine: list[str], epsilon: float, restarts: int | None = None) -> None:
        attacks = [AttackSpec(epsilon, "always", "total", perturbation="pgd", steps=pgd_steps, restarts=restarts)]
        if restarts is None:
            attacks.append(AttackSpec(epsilon, "always", "total", perturbation="fgsm"))
        for attack in attacks:
            attacked = comparison.evaluate_and_compare(results, attack=attack, **compare_kwargs(checkpoint, mine))
            label = attack.perturbation if attack.steps is None else f"pgd-{attack.steps}"
            label += f"x{restarts}" if restarts else ""
            output["rows"] += _rows(attacked["evaluations"], layout, label)
            key = f"{checkpoint} {label} {epsilon:g}"
            output["comparisons"][key] = attacked["comparisons"][checkpoint]
            output["strongest_target"][key] = {m: t[checkpoint] for m, t in attacked["strongest_target"].items()}
            save()

    first, *others = sorted(epsilons, key=lambda e: (e != ST_EPSILON, e))
    for checkpoint, mine in evaluated.items():
        clean = comparison.evaluate_and_compare(results, **compare_kwargs(checkpoint, mine))
        output["rows"] += _rows(clean["evaluations"], layout, "clean")
        output["comparisons"][f"{checkpoint} clean"] = clean["comparisons"][checkpoint]
        save()
        every_decision(checkpoint, mine, first)
        if pgd_restarts > 1:
            every_decision(checkpoint, mine, ST_EPSILON, restarts=pgd_restarts)
        strategic = _strategic(backend, results, mine, seeds, checkpoint, scenarios, probe_scenarios, pgd_steps)
        output["rows"] += _rows(strategic, layout, f"st-pgd-{pgd_steps}")
        for frequency in ST_FREQUENCIES:
            groups = {m: [e for e in strategic if e["model"] == m and e["nominal_frequency"] == frequency] for m in mine}
            key = f"{checkpoint} st-pgd-{pgd_steps} {ST_EPSILON:g} f{frequency:g}"
            output["comparisons"][key] = comparison.compare(groups, _pairs(mine), reps=reps)
        save()
        for epsilon in others:
            every_decision(checkpoint, mine, epsilon)
    return output


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.robustness", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--budget", choices=["default", "smoke"], default="default")
    parser.add_argument("--timesteps", type=int, default=None,
                        help="the robust models' budget, when not the budget's (their runs are then <model><k>k)")
    parser.add_argument("--models", nargs="+", choices=list(ROBUST_MODELS), default=list(ROBUST_MODELS),
                        help="the robust models (each beside the vanilla model it defends, and SafeDQN-X and DQN-X)")
    parser.add_argument("--epsilons", type=float, nargs="+", default=list(EPSILONS))
    parser.add_argument("--checkpoints", nargs="+", choices=list(CHECKPOINTS), default=list(CHECKPOINTS))
    parser.add_argument("--pgd-restarts", type=int, default=PGD_RESTARTS,
                        help=f"random restarts of the extra PGD attack at epsilon {ST_EPSILON} (1: none)")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples of rliable's cross-seed intervals")
    parser.add_argument("--results", default="results")
    add_backend_arguments(parser)
    parser.add_argument("--stages", default="train,evaluate", help="comma-separated: train, evaluate")
    args = parser.parse_args(argv)
    stages = parse_stages(parser, args.stages, ("train", "evaluate"))
    specs = study_specs(args.seeds, args.budget, args.timesteps, args.models)
    with backend_from_arguments(parser, args) as backend:
        output = run_study(specs, backend, args.results, stages, args.epsilons, checkpoints=args.checkpoints,
                           pgd_restarts=args.pgd_restarts, reps=args.reps)
    if output is not None:
        with open(ResultsLayout(args.results).output("robustness.md")) as f:
            print(f.read())
    else:
        print("trained:", ", ".join(spec.name for spec in specs))


if __name__ == "__main__":
    main()
