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
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from experiments.analysis.comparison import compare, compare_evaluations
from experiments.analysis.robustness import (
    MAX_ATTACKED_COLLISIONS,
    ST_FREQUENCIES,
    Cell,
    attack_label,
    cell_label,
    markdown,
    px,
    st_target_of,
    targets_of,
)
from experiments.figures.paper import figure_robustness
from experiments.jobs.records import CHECKPOINTS, ResultsLayout, read_json, record_algorithm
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

#: The defence of the models trained from scratch (experiments.defences' JSON form): the first study's.
ROBUST = {"defence": "adversarial", "epsilon": 0.03, "perturbation": "pgd", "steps": 5, "probability": 0.5, "target": "total"}
#: The library's default rule, which knows indifference (docs/safedqn.md), beside the paper's mean rule.
MARGIN_RULE = DEFAULT_THRESHOLD
#: The fine-tuning defences' budget: 8 px of FreeFlight's 800 px airspace, the middle of the attacks' epsilons
#: (one more adversarial fine-tuning trains at 0.03, the largest).
TRAINING_EPSILON = 0.01
#: SA-DQN's warm-up and ramp, as fractions of the fine-tuning budget: epsilon 0 for the first 10%, then
#: linear to the full epsilon at 80%.
FINE_TUNING_RAMP = [0.1, 0.8]
#: SA-DQN's regulariser with CROWN-IBP bounds (beta from 1 to 0 over the ramp) on a quarter of each batch
#: (CROWN-IBP on the whole batch costs 8.7x a SafeDQN transition). For SafeDQN on the safety part of the
#: violation only (the chosen action stays safe): on the whole decision, at SA-DQN's weight, SafeDQN-X
#: made every other action unsafe and stopped flying (docs/robustness.md). kappa 0.01: a hinge margin of
#: a tenth of the default, so that the regulariser asks for a certificate, not a wide margin.
SA_FINE_TUNING = {
    "defence": "sa", "epsilon": TRAINING_EPSILON, "solver": "crown-ibp", "fraction": 0.25, "kappa": 0.01,
    "epsilon_schedule": FINE_TUNING_RAMP, "violation": "safety",
}  # fmt: skip
SA_FINE_TUNING_DQN = {key: value for key, value in SA_FINE_TUNING.items() if key != "violation"}
#: Adversarial training as the first study's (PGD-5 on half of each batch, aimed at the total Q), on the ramp.
ADVERSARIAL_FINE_TUNING = {**ROBUST, "epsilon": TRAINING_EPSILON, "epsilon_schedule": FINE_TUNING_RAMP}
ADVERSARIAL_FINE_TUNING_03 = {**ADVERSARIAL_FINE_TUNING, "epsilon": 0.03}
#: The checkpoint of a fine-tuning every comparison evaluates: its last. Its selected checkpoint (the best
#: clean validation score) fell at 20,000-80,000 of the 200,000 transitions in the first runs, before or at the
#: start of the ramp (epsilon 0 to 0.004), where the defence has barely acted; the last has trained at the
#: full epsilon for the last fifth of the budget.
FINE_TUNED_CHECKPOINT = "last"
#: The worst-case safety rule at the training epsilon, with CROWN bounds (IBP's keep no action safe on
#: naturally trained networks: docs/robustness.md); ``-wc03`` models act on the worst case over the 0.03 ball.
WORST_CASE_RULE = {"epsilon": TRAINING_EPSILON, "method": "crown"}
WORST_CASE_RULE_03 = {**WORST_CASE_RULE, "epsilon": 0.03}


@dataclass(frozen=True)
class StudyModel:
    """A model of the study: a paper model (:data:`experiments.studies.common.MODELS`) with changes.

    :param base: the paper model it changes.
    :param hyperparameters: over the base's (for a fine-tuned model: what fine-tuning sets, ``robust``).
    :param algorithm: instead of the base's (``"RobustDQN"`` for DQN with a defence).
    :param run_stem: the stem of its run names when another study trained and named it (its runs are shared).
    :param fine_tunes: the study model whose selected checkpoints it fine-tunes (a warm start), seed by seed.
    :param evaluates: the study model whose checkpoints it evaluates with ``robust_selection``: no training.
    :param robust_selection: the worst-case safety rule it acts by (``EvalSpec.robust_selection``).
    """

    base: str
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    algorithm: str | None = None
    run_stem: str | None = None
    fine_tunes: str | None = None
    evaluates: str | None = None
    robust_selection: dict[str, Any] | None = None


#: The vanilla models; those trained robustly from scratch (the first study's: SafeDQN-X with the paper's
#: mean rule and with the margin rule, and DQN-X as RobustDQN, each with :data:`ROBUST`); the vanilla
#: SafeDQN-X-margin (the default rule) and DQN-X fine-tuned with SA-DQN's regulariser (``-sa``) and
#: adversarially (``-advft``; ``-advft03`` at 0.03); and the SafeDQN models again with the worst-case
#: rule over the 0.01 ball (``-wc``) and over the 0.03 ball (``-wc03``). SafeDQN-X-margin is the
#: threshold-rules study's run.
STUDY_MODELS = {
    "DQN-X": StudyModel("DQN-X"),
    "SafeDQN-X": StudyModel("SafeDQN-X"),
    "SafeDQN-X-margin": StudyModel(
        "SafeDQN-X", {"safety_threshold": MARGIN_RULE}, run_stem=rule_model_name("SafeDQN-X", MARGIN_RULE)
    ),
    "SafeDQN-X-adv": StudyModel("SafeDQN-X", {"robust": ROBUST}),
    "SafeDQN-X-margin-adv": StudyModel("SafeDQN-X", {"robust": ROBUST, "safety_threshold": MARGIN_RULE}),
    "DQN-X-adv": StudyModel("DQN-X", {"robust": ROBUST}, algorithm="RobustDQN"),
    "SafeDQN-X-margin-sa": StudyModel("SafeDQN-X", {"robust": SA_FINE_TUNING}, fine_tunes="SafeDQN-X-margin"),
    "SafeDQN-X-margin-advft": StudyModel("SafeDQN-X", {"robust": ADVERSARIAL_FINE_TUNING}, fine_tunes="SafeDQN-X-margin"),
    "SafeDQN-X-margin-advft03": StudyModel("SafeDQN-X", {"robust": ADVERSARIAL_FINE_TUNING_03}, fine_tunes="SafeDQN-X-margin"),
    "DQN-X-sa": StudyModel("DQN-X", {"robust": SA_FINE_TUNING_DQN}, algorithm="RobustDQN", fine_tunes="DQN-X"),
    "DQN-X-advft": StudyModel("DQN-X", {"robust": ADVERSARIAL_FINE_TUNING}, algorithm="RobustDQN", fine_tunes="DQN-X"),
    **{
        f"{model}{suffix}": StudyModel("SafeDQN-X", evaluates=model, robust_selection=rule)
        for suffix, rule in (("-wc", WORST_CASE_RULE), ("-wc03", WORST_CASE_RULE_03))
        for model in ("SafeDQN-X-margin", "SafeDQN-X-margin-sa", "SafeDQN-X-margin-advft")
    },
}
#: Each robust model against the vanilla model it defends (beside the comparison with the study's baseline).
DEFENDS = {
    "SafeDQN-X-adv": "SafeDQN-X",
    "SafeDQN-X-margin-adv": "SafeDQN-X-margin",
    "DQN-X-adv": "DQN-X",
    **{m: d.fine_tunes or d.evaluates for m, d in STUDY_MODELS.items() if (d.fine_tunes or d.evaluates)},
}
ROBUST_MODELS = tuple(DEFENDS)
#: The models trained from scratch with a defence, the first study's (seeds 0 and 1 committed).
FROM_SCRATCH = ("SafeDQN-X-adv", "SafeDQN-X-margin-adv", "DQN-X-adv")
#: The study's robust models by default: the warm-started ones and the worst-case rules on their sources.
DEFAULT_MODELS = tuple(m for m in ROBUST_MODELS if m not in FROM_SCRATCH)
#: The strategically-timed attacks' beta is calibrated on other scenarios than the test ones.
PROBE_SCENARIOS = ScenarioSet(100, 10, 400_000)
#: PGD's steps, in the every-decision and the strategically-timed attacks.
PGD_STEPS = 20
#: PGD's random restarts, at every epsilon (the FGSM, PGD and adaptive attacks' strongest is reported).
PGD_RESTARTS = 3
#: Certified rates are measured at every attack epsilon with both bounds, on a sample of the clean decisions:
#: those of every CERTIFY_EVERY-th step of the batched evaluation (CROWN costs about 3.7 ms a decision).
CERTIFY_METHODS = ("ibp", "crown")
CERTIFY_EVERY = 50
#: Envs of each evaluation: 500 play 1000 scenarios about 1.8 times as fast as EvalSpec's 100 under PGD-20
#: (measured on SafeDQN-X), the attack's gradients batched over more decisions.
EVAL_N_ENVS = 500
#: The worst-case rule's CROWN bounds cost about 3 ms a decision: its models meet the first
#: WORST_CASE_SCENARIOS of the test scenarios (paired with every other model's), under PGD and the
#: adaptive attack at every epsilon with a target (MAX_ATTACKED_COLLISIONS).
WORST_CASE_SCENARIOS = 100
#: The attacks (PGD-20 with 3 restarts costs about 60 forward and backward passes a decision) play the first
#: ATTACK_SCENARIOS of the test scenarios, paired across models; clean evaluations and certificates play all.
ATTACK_SCENARIOS = 500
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
    """The stem of the run names of ``model``: ``<stem>-seed<n>`` (an evaluation variant's are its source's)."""
    definition = _study_model(model)
    if definition.evaluates is not None:
        return run_stem(definition.evaluates)
    return definition.run_stem or model


def study_run_name(model: str, seed: int) -> str:
    return run_name(run_stem(model), seed)


def _trained(model: str) -> bool:
    """Whether ``model`` has runs of its own (an evaluation variant has its source's)."""
    return _study_model(model).evaluates is None


def _required(models: Sequence[str]) -> list[str]:
    """``models`` with every model they fine-tune, evaluate or defend, those first."""
    found: list[str] = []

    def add(model: str) -> None:
        definition = _study_model(model)
        for needed in (definition.fine_tunes, definition.evaluates, DEFENDS.get(_base_name(model))):
            if needed is not None:
                add(needed)
        if model not in found:
            found.append(model)

    for model in models:
        add(model)
    return found


def fine_tuning_budget(base: Budget, n_envs: int) -> tuple[int, int]:
    """(transitions, evaluation interval) of a fine-tuning on ``base`` with ``n_envs`` envs: a quarter of the
    natural budget (the issue allows up to all of it), validated and checkpointed five times as often as the
    natural runs."""
    every = max(n_envs, base.eval_every // 5 // n_envs * n_envs)
    return max(every, base.timesteps // 4 // every * every), every


def study_specs(
    seeds: Sequence[int],
    budget: str | Budget = "default",
    timesteps: int | None = None,
    models: Sequence[str] = DEFAULT_MODELS,
) -> list[TrainSpec]:
    """The runs of the study on every seed: the vanilla models that ``models`` defend at ``budget`` (a name
    of :func:`experiments.studies.common.budgets` or a :class:`~experiments.studies.common.Budget`; the paper
    and threshold-rules studies' runs, the same names and specs), DQN-X, the robust models trained from
    scratch at ``timesteps`` (default: the budget's), and the fine-tunings of the vanilla models'
    selected checkpoints (:func:`fine_tuning_budget`). Evaluation variants (the worst-case rule) train nothing.
    """
    unknown = sorted(set(models) - set(ROBUST_MODELS))
    if unknown:
        raise ValueError(f"unknown robust models {unknown}; choose from {list(ROBUST_MODELS)}")
    base = budget_of(budget, seeds)
    timesteps = base.timesteps if timesteps is None else timesteps
    if timesteps % base.eval_every:
        raise ValueError(f"--timesteps {timesteps} must be a multiple of the budget's evaluation interval {base.eval_every}")
    everything = _required(["DQN-X", *models])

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

    def fine_tuning_specs(model: str) -> list[TrainSpec]:
        definition = _study_model(model)
        assert definition.fine_tunes is not None
        return [
            dataclasses.replace(
                natural,
                name=study_run_name(model, natural.seed),
                algorithm=definition.algorithm or natural.algorithm,
                timesteps=fine_tuning_budget(base, natural.n_envs)[0],
                eval_every=fine_tuning_budget(base, natural.n_envs)[1],
                hyperparameters=dict(definition.hyperparameters),
                tags={**natural.tags, "model": model, "fine_tunes": definition.fine_tunes},
                warm_start={"run": natural.name, "checkpoint": "selected"},
            )
            for natural in specs_of(definition.fine_tunes, base)
        ]

    robust_budget = dataclasses.replace(base, timesteps=timesteps)
    specs: list[TrainSpec] = []
    for model in filter(_trained, everything):
        if _study_model(model).fine_tunes is not None:
            specs += fine_tuning_specs(model)
        elif model in FROM_SCRATCH:
            specs += specs_of(robust_model_name(model, timesteps, base.timesteps), robust_budget)
        else:
            specs += specs_of(model, base)
    return specs


def study_models(specs: Sequence[TrainSpec], models: Sequence[str]) -> list[str]:
    """The study's models, in order: those the specs train, and the evaluation variants of ``models``
    whose source they train."""
    trained = list(dict.fromkeys(spec.tags["model"] for spec in specs))
    variants = [m for m in _required(models) if not _trained(m) and _study_model(m).evaluates in trained]
    return trained + variants


def _baseline(models: Sequence[str]) -> str:
    for baseline in ("SafeDQN-X-margin", "SafeDQN-X"):
        if baseline in models:
            return baseline
    return models[0]


def _pairs(models: Sequence[str]) -> list[tuple[str, str]]:
    """Every model against the baseline (the default rule's vanilla SafeDQN-X), and each robust model
    against the model it defends."""
    baseline = _baseline(models)
    pairs = [(m, baseline) for m in models if m != baseline]
    return pairs + [
        (m, v) for m in models for v in [DEFENDS.get(_base_name(m))] if v is not None and v in models and v != baseline
    ]


def study_runs(runs: Mapping[str, dict[str, Any]], models: Sequence[str], seeds: Sequence[int]) -> list[dict[str, Any]]:
    """The finished runs of ``models`` (:func:`~experiments.studies.common.comparison_runs`), an evaluation
    variant's being its source's runs under its own name."""
    trained = [m for m in models if _trained(m)]
    found = comparison_runs(runs.values(), trained, seeds=seeds, run_stems={m: run_stem(m) for m in trained})
    by_model = {m: [r for r in found if r["model"] == m] for m in trained}
    for model in models:
        if not _trained(model):
            source = _study_model(model).evaluates
            found += [{**record, "model": model} for record in by_model.get(source, [])]  # type: ignore[arg-type]
    return found


def checkpoint_of(model: str, checkpoint: str) -> str:
    """The checkpoint of ``model``'s runs that the comparisons of ``checkpoint`` evaluate: a fine-tuning's last
    (:data:`FINE_TUNED_CHECKPOINT`), any other run's ``checkpoint``."""
    definition = _study_model(model)
    trained = _study_model(definition.evaluates) if definition.evaluates is not None else definition
    return FINE_TUNED_CHECKPOINT if trained.fine_tunes is not None else checkpoint


def evaluation_options(model: str, checkpoint: str) -> dict[str, Any]:
    """The EvalSpec fields of ``model`` beyond the run's, in the comparisons of ``checkpoint``: its checkpoint
    (:func:`checkpoint_of`) and a variant's worst-case rule."""
    rule = _study_model(model).robust_selection
    return {"checkpoint": checkpoint_of(model, checkpoint), **({} if rule is None else {"robust_selection": dict(rule)})}


def _rows(
    evaluations: Sequence[Mapping[str, Any]], layout: ResultsLayout, kind: str, subset: int | None = None
) -> list[dict[str, Any]]:
    rows = []
    for e in evaluations:
        metrics = dict(e["metrics"])
        rows.append(
            {
                "model": e["model"],
                "seed": e["seed"],
                "run": e["name"],
                "checkpoint": e["checkpoint"],
                "checkpoint_path": os.path.relpath(
                    layout.checkpoint(e["name"], e.get("evaluated_checkpoint", e["checkpoint"])), layout.root
                ),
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
                **({} if subset is None else {"subset": subset}),
                **({"robust_selection": e["robust_selection"]} if e.get("robust_selection") else {}),
            }
        )
    return rows


def _checkpoint_models(layout: ResultsLayout, models: Sequence[str], seeds: Sequence[int], checkpoint: str) -> list[str]:
    """The models whose runs of every seed have this checkpoint (the oldest default-budget runs kept only the
    selected one; an evaluation variant's runs are its source's)."""
    return [m for m in models if all(os.path.exists(layout.checkpoint(study_run_name(m, s), checkpoint)) for s in seeds)]


class Block(NamedTuple):
    """An evaluation phase of the study: one checkpoint's models under one attack (``cell``), the
    preference probes of the strategically-timed attacks (``cell`` None), or the certified rates
    (``certificates``, ``cell`` None)."""

    cell: Cell | None
    models: tuple[str, ...]
    certificates: bool = False
    #: the checkpoint slot of a phase without a cell (the certificates')
    checkpoint: str | None = None


def _training_cost(layout: ResultsLayout, models: Sequence[str], seeds: Sequence[int]) -> dict[str, dict[str, Any]]:
    """model -> the fine-tuning's transitions and its wall time per transition against its natural run's
    (per seed, from the run records: validation included, under whatever load each run met)."""
    cost: dict[str, dict[str, Any]] = {}
    for model in models:
        source = _study_model(model).fine_tunes
        if source is None:
            continue
        ratios, transitions = [], set()
        for seed in seeds:
            paths = [layout.run_record(study_run_name(m, seed)) for m in (model, source)]
            if not all(os.path.exists(path) for path in paths):
                continue
            mine, natural = (read_json(path) for path in paths)
            transitions.add(mine["timesteps"])
            ratios.append((mine["seconds"] / mine["timesteps"]) / (natural["seconds"] / natural["timesteps"]))
        if ratios:
            cost[model] = {"transitions": sorted(transitions), "per_transition_ratio": ratios, "source": source}
    return cost


class RobustnessStudy(Study):
    __doc__ = __doc__
    name = "robustness"
    seeds = (0, 1, 2)
    report_each_phase = True

    def __init__(self) -> None:
        #: (id of a phase's records, reps) -> (the records, kept so that the id stays theirs; the phase's part)
        self._parts: dict[tuple[int, int], tuple[Any, dict[str, Any]]] = {}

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
            default=list(DEFAULT_MODELS),
            help="the robust models (each beside the vanilla model it defends, and DQN-X); the first study's, "
            f"trained from scratch, are {list(FROM_SCRATCH)}",
        )
        parser.add_argument(
            "--epsilons",
            type=float,
            nargs="+",
            default=list(ROBUSTNESS_EPSILONS),
            help="the every-decision attacks' budgets, and those of the certified rates (those with targets first)",
        )
        parser.add_argument(
            "--attack-scenarios",
            type=int,
            default=ATTACK_SCENARIOS,
            help="the first test scenarios every attack plays (clean evaluations and certificates play all of them)",
        )
        parser.add_argument(
            "--worst-case-scenarios",
            type=int,
            default=WORST_CASE_SCENARIOS,
            help="the first test scenarios the worst-case rule's models meet (its CROWN bounds cost about 3 ms a decision)",
        )
        parser.add_argument(
            "--checkpoints",
            nargs="+",
            choices=list(CHECKPOINTS),
            default=["selected"],
            help="the checkpoints evaluated (each where every seed of a model has it)",
        )
        parser.add_argument("--pgd-steps", type=int, default=PGD_STEPS, help="PGD's steps")
        parser.add_argument(
            "--pgd-restarts",
            type=int,
            default=PGD_RESTARTS,
            help="random restarts of PGD and of the adaptive attack (1: none)",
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

    def attack_scenarios(self, args: argparse.Namespace) -> ScenarioSet:
        """The first ``--attack-scenarios`` of the test scenarios: those every attack plays."""
        scenarios = scenarios_of(args)
        return ScenarioSet(min(args.attack_scenarios, scenarios.n), scenarios.n_routes, scenarios.base_seed)

    def probe_scenarios(self, args: argparse.Namespace) -> ScenarioSet:
        return ScenarioSet(args.probe_scenarios, PROBE_SCENARIOS.n_routes, PROBE_SCENARIOS.base_seed)

    def evaluated(self, args: argparse.Namespace) -> dict[str, list[str]]:
        """checkpoint -> the models evaluated there: those whose runs of every seed have it."""
        specs, layout = self.training_specs(args), ResultsLayout(args.results)
        seeds, models = sorted({spec.seed for spec in specs}), study_models(specs, args.models)
        found = {c: _checkpoint_models(layout, models, seeds, c) for c in args.checkpoints}
        return {c: mine for c, mine in found.items() if mine}

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        # One checkpoint at a time (selected first), in the order of the targets: clean; the certified
        # rates; the every-decision attacks at 0.01; the worst-case rule's models (on the first
        # WORST_CASE_SCENARIOS scenarios, beside the models they act for); the attacks at 0.03; the
        # strategically-timed attacks; then the other epsilons.
        seeds = sorted({spec.seed for spec in self.training_specs(args)})
        scenarios = scenarios_of(args)
        attacked = self.attack_scenarios(args)
        subset = ScenarioSet(min(args.worst_case_scenarios, scenarios.n), scenarios.n_routes, scenarios.base_seed)
        epsilons = sorted(args.epsilons, key=lambda e: (e not in MAX_ATTACKED_COLLISIONS, e))
        for checkpoint, found in self.evaluated(args).items():
            chosen = study_runs(runs, found, seeds)
            plain = [m for m in found if _trained(m)]
            variants = [m for m in found if not _trained(m)]

            def specs(
                models: Sequence[str],
                attack: AttackSpec | None,
                on: ScenarioSet = scenarios,
                checkpoint: str = checkpoint,
                chosen: list[dict[str, Any]] = chosen,
                **options: Any,
            ) -> list[EvalSpec]:
                mine = [r for r in chosen if r["model"] in models]
                return comparison_specs(
                    mine, models, on, (checkpoint,), attack, n_envs=EVAL_N_ENVS,
                    options={m: {**evaluation_options(m, checkpoint), **options} for m in models},
                )  # fmt: skip

            def attacks(epsilon: float) -> list[AttackSpec]:
                pgd = {"steps": args.pgd_steps, "restarts": args.pgd_restarts if args.pgd_restarts > 1 else None}
                return [
                    AttackSpec(epsilon, "always", "total", perturbation="fgsm"),
                    AttackSpec(epsilon, "always", "total", perturbation="pgd", **pgd),
                    AttackSpec(epsilon, "always", "total", perturbation="violation-pgd", **pgd),
                ]

            def every_decision(models: Sequence[str], epsilon: float, on: ScenarioSet = attacked,
                               skip: Sequence[str] = (), checkpoint: str = checkpoint) -> list[Phase]:  # fmt: skip
                label = None if on is attacked else on.n
                return [
                    Phase(
                        f"{attack_label(a)} at {px(epsilon)}" + ("" if label is None else f" on {label} scenarios"),
                        specs(models, a, on),
                        Block(Cell(checkpoint, attack_label(a), epsilon, None, label), tuple(models)),
                    )
                    for a in attacks(epsilon)
                    if a.perturbation not in skip
                ]

            yield Phase("clean", specs(plain, None), Block(Cell(checkpoint, "clean", 0.0), tuple(plain)))
            yield Phase(
                "certified rates",
                self.certificate_specs(args, chosen, plain, checkpoint),
                Block(None, tuple(plain), True, checkpoint),
            )
            # A plain loop, not ``yield from``: the runner sends each phase's records into this generator.
            # At each epsilon with a target: the plain models on the attack scenarios, then every worst-case
            # rule's model (whatever its own ball) beside its source on the subset, clean first.
            sources = [source for m in variants for source in [_study_model(m).evaluates] if source is not None]
            compared = list(dict.fromkeys([*sources, *variants]))
            for index, epsilon in enumerate(e for e in epsilons if e in MAX_ATTACKED_COLLISIONS):
                for phase in every_decision(plain, epsilon):
                    yield phase
                if not variants:
                    continue
                if index == 0:
                    yield Phase(
                        f"clean on {subset.n} scenarios",
                        specs(compared, None, subset),
                        Block(Cell(checkpoint, "clean", 0.0, None, subset.n), tuple(compared)),
                    )  # fmt: skip
                for phase in every_decision(compared, epsilon, subset, skip=("fgsm",)):
                    yield phase
            probes = yield Phase(
                "preference probes", self.probe_specs(args, runs, plain, seeds, checkpoint), Block(None, tuple(plain))
            )
            label = f"st-pgd-{args.pgd_steps}"
            yield Phase(
                "strategically-timed attacks",
                self.strategic_specs(args, runs, probes, checkpoint),
                Block(Cell(checkpoint, label, ST_EPSILON, None), tuple(plain)),
            )
            for epsilon in [e for e in epsilons if e not in MAX_ATTACKED_COLLISIONS]:
                for phase in every_decision(plain, epsilon):
                    yield phase

    def certificate_specs(
        self, args: argparse.Namespace, chosen: Sequence[Mapping[str, Any]], models: Sequence[str], checkpoint: str
    ) -> list[EvalSpec]:
        """Clean evaluations that certify a sample of the decisions (every :data:`CERTIFY_EVERY`-th step) at
        each epsilon, with IBP and CROWN; for a SafeDQN also the safety part with CROWN (the action stays safe)."""
        specs: list[EvalSpec] = []
        mine = [r for r in chosen if r["model"] in models]
        for record in sorted(mine, key=lambda r: (list(models).index(r["model"]), r["seed"])):
            safedqn = "safety" in targets_of(record_algorithm(dict(record)))
            kinds = [(method, "decision") for method in CERTIFY_METHODS] + ([("crown", "safety")] if safedqn else [])
            for epsilon in sorted(args.epsilons):
                for method, part in kinds:
                    certificate = {"method": method, "part": part, "every": CERTIFY_EVERY}
                    specs.append(
                        evaluation_of(
                            dict(record),
                            scenarios_of(args).n_routes,
                            scenarios_of(args),
                            checkpoint=checkpoint_of(record["model"], checkpoint),
                            certify_epsilon=epsilon,
                            certificate=certificate,
                            n_envs=EVAL_N_ENVS,
                            tags={"model": record["model"], "seed": record["seed"], "certificate": certificate},
                        )  # fmt: skip
                    )
        return specs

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
                checkpoint=checkpoint_of(m, checkpoint),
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
                        self.attack_scenarios(args).n_routes,
                        self.attack_scenarios(args),
                        checkpoint=checkpoint_of(probe["model"], checkpoint),
                        attack=attack,
                        keep_episodes=True,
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

    def _phase_part(
        self, args: argparse.Namespace, block: Block, evaluated_records: Sequence[Mapping[str, Any]], layout: ResultsLayout
    ) -> dict[str, Any]:
        """One phase's rows, certified rates, comparisons and strongest targets."""
        part: dict[str, Any] = {"certified": [], "rows": [], "comparisons": {}, "strongest_target": {}}
        slot = block.cell.checkpoint if block.cell is not None else block.checkpoint
        # A fine-tuning's evaluations are of its last checkpoint (checkpoint_of): compared in the slot's cells.
        records = [
            {**e, "checkpoint": slot or e["checkpoint"], "evaluated_checkpoint": e["checkpoint"]} for e in evaluated_records
        ]
        if block.certificates:
            part["certified"] = [
                {
                    "model": e["model"], "seed": e["seed"], "checkpoint": e["checkpoint"], **e["certificate"],
                    "rate": e["metrics"]["certified_rate"],
                }
                for e in records
            ]  # fmt: skip
            return part
        if block.cell is None:  # the probes: they only set the next phase's beta
            return part
        cell, mine = block.cell, list(block.models)
        part["rows"] = _rows(records, layout, cell.attack, cell.scenarios)
        if cell.attack.startswith("st-"):  # one phase, compared at each nominal frequency
            for frequency in ST_FREQUENCIES:
                groups = {m: [e for e in records if e["model"] == m and e["nominal_frequency"] == frequency] for m in mine}
                label = cell_label(cell._replace(frequency=frequency))
                part["comparisons"][label] = compare(groups, _pairs(mine), reps=args.reps)
            return part
        attacked = cell.attack != "clean"
        compared = compare_evaluations(records, mine, _baseline(mine), (cell.checkpoint,), attacked, _pairs(mine), args.reps)
        label = cell_label(cell)
        part["comparisons"][label] = compared["comparisons"][cell.checkpoint]
        if attacked:
            part["strongest_target"][label] = {m: t[cell.checkpoint] for m, t in compared["strongest_target"].items()}
        return part

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (OUTPUT,)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        specs, layout = self.training_specs(args), ResultsLayout(args.results)
        seeds = sorted({spec.seed for spec in specs})
        models = study_models(specs, args.models)
        definitions = {m: _study_model(m) for m in models}
        algorithm_of = {m: next(s.algorithm for s in specs if s.tags["model"] == run_model) for m in models
                        for run_model in [definitions[m].evaluates or m]}  # fmt: skip
        output: dict[str, Any] = {
            "robust": ROBUST,
            "scenarios": dataclasses.asdict(scenarios_of(args)),
            "worst_case_scenarios": min(args.worst_case_scenarios, scenarios_of(args).n),
            "attack_scenarios": self.attack_scenarios(args).n,
            "seeds": seeds,
            "models": models,
            "algorithms": algorithm_of,
            "hyperparameters": {m: definitions[m].hyperparameters for m in models},
            "fine_tunes": {m: definitions[m].fine_tunes for m in models if definitions[m].fine_tunes},
            "robust_selection": {m: definitions[m].robust_selection for m in models if definitions[m].robust_selection},
            "timesteps": {
                m: sorted({s.timesteps for s in specs if s.tags["model"] == (definitions[m].evaluates or m)}) for m in models
            },
            "epsilons": sorted(args.epsilons),
            "certify_every": CERTIFY_EVERY,
            "st_epsilon": ST_EPSILON,
            "pgd_steps": args.pgd_steps,
            "pgd_restarts": args.pgd_restarts,
            "defends": {m: DEFENDS[_base_name(m)] for m in models if _base_name(m) in DEFENDS},
            "rows": [],
            "certified": [],
            "comparisons": {},
            "strongest_target": {},
        }
        output["training_cost"] = _training_cost(layout, models, seeds)
        evaluated = self.evaluated(args)
        output["skipped"] = sorted({m for m in models if not any(m in mine for mine in evaluated.values())})
        current = {id(records) for _, records in evidence.phases}
        self._parts = {key: value for key, value in self._parts.items() if key[0] in current}  # another run's
        for phase, evaluated_records in evidence.phases:
            # The report is written after every phase from all the phases so far: each phase's part is computed
            # once (its records do not change within a run), so that the study does not slow down as it goes.
            key = (id(evaluated_records), args.reps)
            if key not in self._parts:
                self._parts[key] = (evaluated_records, self._phase_part(args, phase.key, evaluated_records, layout))
            part = self._parts[key][1]
            output["certified"] += part["certified"]
            output["rows"] += part["rows"]
            output["comparisons"].update(part["comparisons"])
            output["strongest_target"].update(part["strongest_target"])
        return {OUTPUT: output}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {"robustness.md": markdown(outputs[OUTPUT])}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        path = figure_robustness(results)
        if path is None and not os.path.exists(os.path.join(results, OUTPUT)):
            raise MissingResults(f"{results} has no {OUTPUT}, the data the figure is drawn from: run the evaluate stage first")
        return [] if path is None else [path]


STUDY = RobustnessStudy()
