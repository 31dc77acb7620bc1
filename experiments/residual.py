"""Residual hidden layers, as the paper's networks have, beside the plain ones (issue 15.4).

SafeDQN-X-res is SafeDQN-X with ``policy_kwargs["residual"] = True`` (SafeDQN's residual trunk);
DQN-X-res is DQN-X with the same hidden layers made residual through
:class:`sb3_safedqn.common.torch_layers.ResidualMlpExtractor` (SB3's DQN has no residual option: the
extractor holds the YAML's ``net_arch`` with residual connections, and the Q-network's own
``net_arch`` is empty, so only its output layer follows). Everything else is the paper study's
DQN-X and SafeDQN-X (hyperparams/safedqn.yml, the mean rule), whose runs in ``--results`` are reused.
Every model meets the same 1000 ten-route scenarios, and each residual model is compared with its
plain one across seeds (rliable).

    python -m experiments.residual [--seeds 0 1] [--budget default|paper|smoke] [--results results]

Outputs in ``--results``: residual.json and residual.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Sequence
from typing import Any

from experiments import comparison
from experiments.cli import add_backend_arguments, backend_from_arguments
from experiments.paper import Budget, budgets, run_name, training_specs
from experiments.records import ResultsLayout, write_json
from experiments.runner import Backend
from experiments.specs import ScenarioSet, TrainSpec

#: Each residual model and the plain model it changes.
RESIDUAL_OF = {"DQN-X-res": "DQN-X", "SafeDQN-X-res": "SafeDQN-X"}
SCENARIOS = ScenarioSet(1000, 10, 200_000)


def residual_policy_kwargs(algorithm: str, policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The plain network's ``policy_kwargs`` with residual hidden layers of the same sizes."""
    if algorithm == "SafeDQN":
        return {**policy_kwargs, "residual": True}
    return {
        **policy_kwargs, "net_arch": [], "features_extractor_class": "ResidualMlpExtractor",
        "features_extractor_kwargs": {"net_arch": list(policy_kwargs["net_arch"])},
    }  # fmt: skip


def study_specs(seeds: Sequence[int], budget: str | Budget = "default") -> list[TrainSpec]:
    """The plain DQN-X and SafeDQN-X runs of the paper study and their residual versions, on every seed."""
    base = dataclasses.replace(budgets()[budget] if isinstance(budget, str) else budget, seeds=tuple(seeds))
    plain = training_specs(base, models=tuple(RESIDUAL_OF.values()), k_curves=False)
    residual = []
    for model, of in RESIDUAL_OF.items():
        for spec in (s for s in plain if s.tags["model"] == of):
            policy_kwargs = residual_policy_kwargs(spec.algorithm, spec.hyperparameters["policy_kwargs"])
            residual.append(dataclasses.replace(
                spec, name=run_name(model, spec.seed), tags={**spec.tags, "model": model},
                hyperparameters={**spec.hyperparameters, "policy_kwargs": policy_kwargs},
            ))  # fmt: skip
    return plain + residual


def run_study(specs: Sequence[TrainSpec], backend: Backend, results: str, scenarios: ScenarioSet = SCENARIOS,
              reps: int = 2000) -> dict[str, Any]:  # fmt: skip
    """Train, evaluate every checkpoint that every run has, and compare each residual model with its plain one."""
    backend.run(specs, results, "training")
    layout = ResultsLayout(results)
    seeds = sorted({spec.seed for spec in specs})
    models = [*RESIDUAL_OF.values(), *RESIDUAL_OF]
    checkpoints = [c for c in ("selected", "last") if all(os.path.exists(layout.checkpoint(s.name, c)) for s in specs)]
    compared = comparison.evaluate_and_compare(
        results, models, "DQN-X", backend, scenarios, checkpoints, seeds=seeds, reps=reps,
        pairs=list(RESIDUAL_OF.items()),
    )  # fmt: skip
    output = {
        "scenarios": dataclasses.asdict(scenarios), "seeds": seeds, "models": models,
        "timesteps": sorted({spec.timesteps for spec in specs}),
        "policy_kwargs": {spec.tags["model"]: spec.hyperparameters["policy_kwargs"] for spec in specs},
        "comparisons": compared["comparisons"], "evaluations": compared["evaluations"],
    }  # fmt: skip
    write_json(layout.output("residual.json"), output)
    lines = [
        "# Residual hidden layers beside the plain ones", "",
        f"{output['timesteps'][0]:,} transitions per run, seeds {seeds}, {scenarios.n} paired {scenarios.n_routes}-route "
        f"scenarios (seeds {scenarios.base_seed}+); networks: `{output['policy_kwargs']}`. Rates pool the episodes of "
        "every seed [95% CI over episodes]; IQMs and probabilities of improvement (residual against plain) are "
        "rliable's across seeds. Regenerate with `python -m experiments.residual`.", "",
    ]  # fmt: skip
    for checkpoint, result in output["comparisons"].items():
        lines.append(comparison.markdown_table(result, checkpoint))
    with open(layout.output("residual.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return output


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.residual", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--budget", choices=sorted(budgets()), default="default")
    parser.add_argument("--results", default="results")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples of rliable's cross-seed intervals")
    add_backend_arguments(parser)
    args = parser.parse_args(argv)
    with backend_from_arguments(parser, args) as backend:
        run_study(study_specs(args.seeds, args.budget), backend, args.results, reps=args.reps)
    with open(ResultsLayout(args.results).output("residual.md")) as f:
        print(f.read())


if __name__ == "__main__":
    main()
