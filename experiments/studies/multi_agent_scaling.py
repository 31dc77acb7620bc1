"""Dense airspace: shared SafeDQN-X trained at 20 aircraft with the k-nearest and with the attention
observation, with and without a density curriculum, against DQN-X-dueling and the pilots, from 5 to
50 aircraft.

Every model is one network flying every aircraft of a multi-agent FreeFlight airspace (parameter
sharing), trained with hyperparams/safedqn.yml's settings on airspaces of 20 aircraft (2 airspaces,
40 rows, 5 gradient steps per step as the multi-agent study), no route traffic:

* ``SafeDQN-X-knn``: SafeDQN with the library's default threshold rule, the 3 nearest aircraft;
* ``SafeDQN-X-attn``: the same with the attention observation (the 16 nearest with their mask) read by
  :class:`sb3_safedqn.common.neighbour_attention.NeighbourAttentionExtractor`;
* ``SafeDQN-X-attn-curriculum``: ``SafeDQN-X-attn`` trained through a curriculum over traffic density
  (5, then 10, then 20 aircraft per airspace, from 0, 20% and 40% of the budget: the rows stay, the
  airspaces are traded for aircraft);
* ``DQN-X-dueling-attn``: SB3's DQN with SafeDQN's dueling head and the same attention observation,
  the control for ``SafeDQN-X-attn`` (the same network and inputs without the safety head);
* ``SafeDQN-X-attn-long``: ``SafeDQN-X-attn`` at the long budget (4,000,000 transitions), kept at 1M
  and 2M too, which answers whether success still rises with training.

Each is evaluated at its selected checkpoint (best validation score, 20 airspaces of 20 aircraft) on
``--scenarios`` paired airspace scenarios (every flight of each) at 5, 10, 20, 30 and 50 aircraft,
beside the heuristic pilot and straight-to-goal flights; the long runs also at 1M, 2M and their last
checkpoint at 20 aircraft. Then one compromised aircraft per airspace at 20 aircraft (the multi-agent
study's strategically-timed FGSM on the safety head, DQN's Q). Intervals are over airspace scenarios
(a cluster bootstrap) per seed; across seeds, the per-seed values and the exact permutation test.

    python -m experiments multi_agent_scaling --processes 2            # everything, seeds 0-2
    python -m experiments multi_agent_scaling --models SafeDQN-X-attn DQN-X-dueling-attn --stages train
    python -m experiments multi_agent_scaling --timesteps 8000 --long-timesteps 16000 --scenarios 4   # a smoke run

Outputs: ``multi_agent_scaling.{json,md}`` in ``--report`` (``results``); runs, checkpoints, the
evaluation cache and ``figures/multi_agent_scaling.png`` in ``--results`` (``results/multi_agent_scaling``).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from experiments.analysis.multi_agent_scaling import markdown, scaling_report
from experiments.figures.common import read_output
from experiments.figures.multi_agent import figure_scaling
from experiments.jobs.records import milestone_checkpoint
from experiments.jobs.specs import AttackSpec, EvalSpec, TrainSpec, training_spec
from experiments.studies.multi_agent import (
    ATTACKED_AIRCRAFT,
    BASELINES,
    GRADIENT_STEPS,
    MULTI_AGENT_ENV,
    ST_EPSILON,
    VALIDATION_AIRSPACES,
    VEC_ENV,
    add_evaluation_arguments,
    attack_beta,
    attack_target,
    evaluation_spec,
    flights,
    probe_spec,
)
from experiments.studies.study import Evidence, MissingResults, Phase, Plan, Study

#: Aircraft per airspace in training (the curriculum's last stage), and the scaling evaluation's counts.
TARGET_AIRCRAFT = 20
SCALING_AIRCRAFT = (5, 10, 20, 30, 50)
#: Training rows: 2 airspaces of 20 aircraft (8 of 5 and 4 of 10 in the curriculum's stages).
TRAIN_ROWS = 40
VALIDATION_ROWS = 100
#: The curriculum: (share of the budget where a stage starts, aircraft per airspace).
CURRICULUM = ((0.0, 5), (0.2, 10), (0.4, TARGET_AIRCRAFT))
#: The attention observation: the k nearest others with their mask, read by the attention extractor.
ATTENTION_NEIGHBOURS = 16
KNN_ENV = {**MULTI_AGENT_ENV, "n_aircraft": TARGET_AIRCRAFT}
ATTENTION_ENV = {**KNN_ENV, "k_neighbors": ATTENTION_NEIGHBOURS, "neighbour_mask": True}
ATTENTION_POLICY = {
    "features_extractor_class": "NeighbourAttentionExtractor",
    "features_extractor_kwargs": {"n_neighbours": ATTENTION_NEIGHBOURS, "neighbour_dim": 4},
}
#: The budgets: the models' and the long runs' (whose milestones are the shorter budgets).
TIMESTEPS = 1_000_000
LONG_TIMESTEPS = 4_000_000
SEEDS = (0, 1, 2)
OUTPUT = "multi_agent_scaling.json"


@dataclass(frozen=True)
class ScalingModel:
    """One shared model of the study.

    :param algorithm: ``"SafeDQN"`` or ``"DQN"``.
    :param env: the training env's settings over the YAML's.
    :param hyperparameters: over the YAML's (``policy_kwargs`` merge key by key).
    :param policy: the policy (``"DuelingMlpPolicy"`` for the control).
    :param curriculum: whether it trains through :data:`CURRICULUM`.
    :param long: whether it trains for the long budget, kept at :data:`LONG_MILESTONES` too.
    """

    algorithm: str
    env: dict[str, Any]
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    policy: str = "MlpPolicy"
    curriculum: bool = False
    long: bool = False


ATTENTION = {"policy_kwargs": ATTENTION_POLICY}
MODELS = {
    "SafeDQN-X-knn": ScalingModel("SafeDQN", KNN_ENV),
    "SafeDQN-X-attn": ScalingModel("SafeDQN", ATTENTION_ENV, ATTENTION),
    "SafeDQN-X-attn-curriculum": ScalingModel("SafeDQN", ATTENTION_ENV, ATTENTION, curriculum=True),
    "DQN-X-dueling-attn": ScalingModel("DQN", ATTENTION_ENV, ATTENTION, policy="DuelingMlpPolicy"),
    "SafeDQN-X-attn-long": ScalingModel("SafeDQN", ATTENTION_ENV, ATTENTION, long=True),
}
#: (model, baseline) pairs compared on the same flights and across seeds: the safety head, the
#: observation, the curriculum, and the budget.
PAIRS = (
    ("SafeDQN-X-attn", "DQN-X-dueling-attn"),
    ("SafeDQN-X-attn", "SafeDQN-X-knn"),
    ("SafeDQN-X-attn-curriculum", "SafeDQN-X-attn"),
    ("SafeDQN-X-attn-long", "SafeDQN-X-attn"),
)


def run_name(model: str, seed: int) -> str:
    return f"MAS-{model}-seed{seed}"


def _eval_every(timesteps: int, points: int) -> int:
    """``points`` validation points per run, each on a step of the training rows."""
    every = timesteps // points
    if timesteps % points or every % TRAIN_ROWS:
        raise ValueError(
            f"a budget must split into {points} validation points on steps of {TRAIN_ROWS} rows (a multiple of "
            f"{points * TRAIN_ROWS} transitions), got {timesteps:,}"
        )
    return every


def training_specs(
    seeds: Sequence[int], models: Sequence[str], timesteps: int = TIMESTEPS, long_timesteps: int = LONG_TIMESTEPS
) -> list[TrainSpec]:
    """Every model on every seed: seed by seed, the long runs last. A long run has 20 validation points,
    so that its milestones (a quarter and a half of its budget: 1M and 2M of 4M) fall on them."""
    specs = []
    for seed in seeds:
        for model in models:
            definition = MODELS[model]
            budget = long_timesteps if definition.long else timesteps
            every = _eval_every(budget, 20 if definition.long else 10)
            curriculum = None
            if definition.curriculum:
                # Each stage from a step of the rows (a curriculum starts a stage on a step).
                curriculum = [[int(share * budget) // TRAIN_ROWS * TRAIN_ROWS, {"n_aircraft": n}] for share, n in CURRICULUM]
            spec = training_spec(
                run_name(model, seed),
                definition.algorithm,
                budget,
                seed,
                validation=flights(*VALIDATION_AIRSPACES, TARGET_AIRCRAFT),
                eval_every=every,
                env_kwargs=definition.env,
                hyperparameters={**definition.hyperparameters, "gradient_steps": GRADIENT_STEPS},
                tags={"model": model, "aircraft": TARGET_AIRCRAFT},
                n_envs=TRAIN_ROWS,
                vec_env=VEC_ENV,
                validation_n_envs=VALIDATION_ROWS,
                policy=definition.policy,
                curriculum=curriculum,
                milestones=[budget // 4, budget // 2] if definition.long else [],
            )
            specs.append(spec)
    return sorted(specs, key=lambda s: MODELS[s.tags["model"]].long)


def budget_checkpoints(record: Mapping[str, Any]) -> list[tuple[int, str]]:
    """(transitions, checkpoint) of a long run's budget points: its milestones, then its last checkpoint."""
    milestones = record["spec"].get("milestones", [])
    return [(t, milestone_checkpoint(t)) for t in milestones] + [(record["timesteps"], "last")]


class MultiAgentScalingStudy(Study):
    __doc__ = __doc__
    name = "multi_agent_scaling"
    results = os.path.join("results", "multi_agent_scaling")
    seeds = SEEDS
    report_each_phase = True

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
        parser.add_argument("--timesteps", type=int, default=TIMESTEPS, help="training transitions of every model")
        parser.add_argument("--long-timesteps", type=int, default=LONG_TIMESTEPS, help="training transitions of the long runs")
        add_evaluation_arguments(parser, SCALING_AIRCRAFT, OUTPUT)

    def check(self, parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
        for name in ("timesteps", "long_timesteps", "scenarios"):
            if getattr(args, name) < 1:
                parser.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
        if any(n < 1 for n in args.aircraft):
            parser.error(f"--aircraft must be counts of at least 1, got {args.aircraft}")
        try:
            self.training_specs(args)
        except ValueError as error:
            parser.error(str(error))

    def output_folder(self, args: argparse.Namespace) -> str:
        return str(args.report)

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        return training_specs(args.seeds, args.models, args.timesteps, args.long_timesteps)

    def trained(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> list[tuple[str, int, dict[str, Any]]]:
        """(model, seed, run record) of every finished run of the study's models and seeds."""
        found = [(m, s, runs.get(run_name(m, s))) for m in args.models for s in args.seeds]
        return [(m, s, r) for m, s, r in found if r is not None]

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        trained = self.trained(args, runs)
        players: list[tuple[str, int | None, dict[str, Any] | None]] = [(name, None, None) for name in BASELINES]
        players += [(model, seed, record) for model, seed, record in trained]
        yield Phase(
            "clean flights",
            [
                evaluation_spec(name, seed, record, n, args.scenarios, timed=True)
                for name, seed, record in players
                for n in args.aircraft
            ],
        )
        long_runs = [(m, s, r) for m, s, r in trained if MODELS[m].long]
        if long_runs:
            yield Phase(
                "budget",
                [
                    evaluation_spec(m, s, r, TARGET_AIRCRAFT, args.scenarios, checkpoint=c, timed=True, transitions=t)
                    for m, s, r in long_runs
                    for t, c in budget_checkpoints(r)
                ],
            )
        if args.no_attack or not trained:
            return
        probes = yield Phase("preference probes", [probe_spec(m, s, r, TARGET_AIRCRAFT) for m, s, r in trained])
        attacks: list[EvalSpec] = []
        for (model, seed, record), probe in zip(trained, probes, strict=True):
            attack = AttackSpec(ST_EPSILON, "st", attack_target(record), attack_beta(probe), aircraft=ATTACKED_AIRCRAFT)
            attacks.append(evaluation_spec(model, seed, record, TARGET_AIRCRAFT, args.scenarios, attack))
        yield Phase("one attacked aircraft", attacks)

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (OUTPUT,)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        trained = self.trained(args, evidence.runs)
        data = scaling_report(
            evidence.phase("clean flights"),
            evidence.phase("budget"),
            evidence.phase("one attacked aircraft"),
            [r for _, _, r in trained],
            PAIRS,
            args.reps,
        )
        budget = {
            "timesteps": args.timesteps,
            "long_timesteps": args.long_timesteps,
            "seeds": list(args.seeds),
            "models": list(args.models),
            "scenarios": args.scenarios,
            "aircraft": list(args.aircraft),
            "train_aircraft": TARGET_AIRCRAFT,
            "curriculum": [list(stage) for stage in CURRICULUM],
        }
        return {OUTPUT: {"command": args.command, "budget": budget, **data}}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {"multi_agent_scaling.md": markdown(outputs[OUTPUT])}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        data = read_output(str(args.report), OUTPUT)
        if not data:
            raise MissingResults(
                f"{args.report} has no {OUTPUT}, which the figure is drawn from: the evaluate stage writes it "
                "(python -m experiments multi_agent_scaling --stages evaluate)"
            )
        return [figure_scaling(data, results)]


STUDY = MultiAgentScalingStudy()
