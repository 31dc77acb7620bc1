"""Why the training settings in hyperparams/safedqn.yml differ from the paper's: SafeDQN-X with each
subset of the three deviations, from the paper's settings (none of them) to ours (all three).

Each run trains SafeDQN-X (random 3-25 routes, k = 3) with the YAML's hyperparameters, then its
last checkpoint is evaluated greedily on 200 seeded scenarios with random 3-25 routes. Success,
collision and max-step rates do not depend on the reward.

    python -m experiments.ablation [--timesteps 400000] [--seeds 0] [--processes 2] [--results results/ablation]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Sequence
from typing import Any

from experiments.records import ResultsLayout, write_json
from experiments.runner import Backend, make_backend
from experiments.settings import evaluation_env_kwargs, load_settings
from experiments.specs import EvalSpec, ScenarioSet, TrainSpec, training_spec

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
X_ENV = {"n_routes": [3, 25], "observation": "knn", "k_neighbors": 3}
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
            spec = training_spec(name, "SafeDQN", timesteps, seed, VALIDATION, eval_every or timesteps // 4,
                                 hyperparameters={"safety_threshold": "mean"}, tags={"setting": label(kept)})  # fmt: skip
            # The env settings replace the YAML's (they do not merge): what is not kept is the env's default.
            specs.append(dataclasses.replace(spec, env_kwargs=env))
    return specs


def run_ablation(specs: Sequence[TrainSpec], backend: Backend, results: str) -> list[dict[str, Any]]:
    """Train every spec, evaluate each last checkpoint, and return one row per run."""
    backend.run(specs, results, "training")
    evaluations = [
        EvalSpec(
            spec.name,
            spec.algorithm,
            evaluation_env_kwargs(spec.env_kwargs),
            EVALUATION,
            checkpoint="last",
            tags={"setting": spec.tags["setting"], "seed": spec.seed},
        )  # fmt: skip
        for spec in specs
    ]
    rows = backend.run(evaluations, results, "evaluation")
    write_json(ResultsLayout(results).output("ablation.json"), rows)
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.ablation", description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=400_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--processes", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--results", default=os.path.join("results", "ablation"))
    args = parser.parse_args(argv)
    with make_backend("local", processes=args.processes) as backend:
        rows = run_ablation(ablation_specs(args.timesteps, args.seeds), backend, args.results)
    print(f"SafeDQN-X, {args.timesteps:,} transitions, last checkpoint, 200 scenarios with 3-25 routes")
    print(f"{'setting':<68} {'seed':>4} {'success':>8} {'collision':>10} {'max-step':>9}")
    for row in rows:
        m = row["metrics"]
        rates = f"{m['success_rate']:>8.1%} {m['collision_rate']:>10.1%} {m['max_step_rate']:>9.1%}"
        print(f"{row['setting']:<68} {row['seed']:>4} {rates}")


if __name__ == "__main__":
    main()
