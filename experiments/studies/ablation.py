"""Why the training settings in hyperparams/safedqn.yml differ from the paper's: SafeDQN-X with each
subset of the three deviations, from the paper's settings (none of them) to ours (all three).

Each run trains SafeDQN-X (random 3-25 routes, k = 3) with the YAML's hyperparameters, then its
last checkpoint is evaluated greedily on 200 seeded scenarios with random 3-25 routes. Success,
collision and max-step rates do not depend on the reward.

    python -m experiments ablation [--timesteps 400000] [--seeds 0] [--processes 2] [--results results/ablation]

Outputs in ``--results``: ablation.json (one row per run) and ablation.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import Any

from experiments.analysis.formatting import percent
from experiments.jobs.settings import evaluation_env_kwargs, load_settings
from experiments.jobs.specs import EvalSpec, ScenarioSet, TrainSpec, training_spec
from experiments.studies.common import PAPER_RULE, X_ENV
from experiments.studies.study import Evidence, Phase, Plan, Study

#: Which of the YAML's env settings (the deviations from the paper) each run keeps, in the order of
#: docs/reproduction.md's table. The others are left at the env's defaults: the paper's.
KEPT_DEVIATIONS = (
    (),
    ("progress_reward",),
    ("progress_reward", "conflict_penalty"),
    ("relative_positions",),
    ("relative_positions", "progress_reward"),
    ("relative_positions", "progress_reward", "conflict_penalty"),
)
EVALUATION = ScenarioSet(200, None, 10_000)  # the env draws 3-25 routes for each seed
VALIDATION = ScenarioSet(100, 10, 300_000)


def label(kept: Sequence[str]) -> str:
    return "paper settings" + "".join(f" + {name}" for name in kept)


def ablation_specs(timesteps: int, seeds: Sequence[int], eval_every: int | None = None) -> list[TrainSpec]:
    """One SafeDQN-X run per kept subset of the deviations and seed."""
    yaml_env = load_settings("safedqn").env_kwargs
    deviations = set(yaml_env) - set(X_ENV)
    specs = []
    for kept in KEPT_DEVIATIONS:
        unknown = sorted(set(kept) - deviations)
        if unknown:
            raise ValueError(f"the ablation keeps {unknown}, which hyperparams/safedqn.yml does not set")
        env = {**X_ENV, **{name: yaml_env[name] for name in kept}}
        for seed in seeds:
            name = "SafeDQN-X-" + ("-".join(kept).replace("_", "") or "paper") + f"-seed{seed}"
            spec = training_spec(
                name,
                "SafeDQN",
                timesteps,
                seed,
                VALIDATION,
                eval_every or timesteps // 4,
                hyperparameters=PAPER_RULE,
                tags={"setting": label(kept)},
            )
            # The env settings replace the YAML's (they do not merge): what is not kept is the env's default.
            specs.append(dataclasses.replace(spec, env_kwargs=env))
    return specs


def markdown(rows: Sequence[Mapping[str, Any]], timesteps: int) -> str:
    """The rows as a table: each setting's success, collision and max-step rates."""
    lines = [
        f"# SafeDQN-X with each subset of the training settings' deviations, {timesteps:,} transitions",
        "",
        f"Last checkpoints, {EVALUATION.n} scenarios with 3-25 routes (seeds from {EVALUATION.base_seed}).",
        "",
        "| setting | seed | success | collision | max-step |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        m = row["metrics"]
        lines.append(
            f"| {row['setting']} | {row['seed']} | {percent(m['success_rate'])} | {percent(m['collision_rate'])} | "
            f"{percent(m['max_step_rate'])} |"
        )
    return "\n".join(lines) + "\n"


class AblationStudy(Study):
    __doc__ = __doc__
    name = "ablation"
    results = os.path.join("results", "ablation")
    seeds = (0,)

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--timesteps", type=int, default=400_000)

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        return ablation_specs(args.timesteps, args.seeds)

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        yield Phase(
            "evaluation",
            [
                EvalSpec(
                    spec.name,
                    spec.algorithm,
                    evaluation_env_kwargs(spec.env_kwargs),
                    EVALUATION,
                    checkpoint="last",
                    tags={"setting": spec.tags["setting"], "seed": spec.seed},
                )
                for spec in self.training_specs(args)
            ],
        )

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return ("ablation.json",)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        return {"ablation.json": list(evidence.evaluations)}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {"ablation.md": markdown(outputs["ablation.json"], args.timesteps)}


STUDY = AblationStudy()
