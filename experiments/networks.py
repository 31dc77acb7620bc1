"""Network variants beside the plain networks: residual hidden layers (issue 15.4) and a dueling DQN.

``--variant residual``: SafeDQN-X-res is SafeDQN-X with ``policy_kwargs["residual"] = True``
(SafeDQN's residual trunk); DQN-X-res is DQN-X with the same hidden layers made residual through
:class:`sb3_safedqn.common.torch_layers.ResidualMlpExtractor` (SB3's DQN has no residual option: the
extractor holds the YAML's ``net_arch`` with residual connections, and the Q-network's own
``net_arch`` is empty, so only its output layer follows). Each is compared with its plain model.

``--variant dueling``: DQN-X-dueling is DQN-X with a dueling head
(:class:`sb3_safedqn.common.dueling.DuelingDQNPolicy`, the head SafeDQN's two networks have), the
reference code's baseline architecture (the paper says "traditional DQN"). It is compared with
DQN-X (what the head does) and SafeDQN-X with it (the safety head against a DQN of the same
architecture).

Everything else is the paper study's DQN-X and SafeDQN-X (hyperparams/safedqn.yml, the mean rule),
whose runs in ``--results`` are reused. Every model meets the same 1000 ten-route scenarios, and
the pairs are compared across seeds (rliable).

    python -m experiments.networks [--variant residual|dueling] [--seeds 0 1] [--budget default|paper|smoke]
                                   [--results results]

Outputs in ``--results``: residual.{json,md} or dueling.{json,md}.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

from experiments import comparison
from experiments.cli import add_backend_arguments, backend_from_arguments
from experiments.paper import Budget, budgets, run_name, training_specs
from experiments.records import ResultsLayout, write_json
from experiments.runner import Backend
from experiments.specs import ScenarioSet, TrainSpec

SCENARIOS = ScenarioSet(1000, 10, 200_000)


def residual_policy_kwargs(algorithm: str, policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The plain network's ``policy_kwargs`` with residual hidden layers of the same sizes."""
    if algorithm == "SafeDQN":
        return {**policy_kwargs, "residual": True}
    return {
        **policy_kwargs, "net_arch": [], "features_extractor_class": "ResidualMlpExtractor",
        "features_extractor_kwargs": {"net_arch": list(policy_kwargs["net_arch"])},
    }  # fmt: skip


def _residual(spec: TrainSpec) -> TrainSpec:
    policy_kwargs = residual_policy_kwargs(spec.algorithm, spec.hyperparameters["policy_kwargs"])
    return dataclasses.replace(spec, hyperparameters={**spec.hyperparameters, "policy_kwargs": policy_kwargs})


def _dueling(spec: TrainSpec) -> TrainSpec:
    return dataclasses.replace(spec, policy="DuelingMlpPolicy")


class Variant(NamedTuple):
    """A network variant: its models (each the plain model it changes), how it changes a run, and the pairs compared."""

    title: str
    models: dict[str, str]  # variant model -> the plain model it changes
    change: Callable[[TrainSpec], TrainSpec]
    pairs: tuple[tuple[str, str], ...]  # (model, baseline)
    output: str  # file stem in --results


VARIANTS = {
    "residual": Variant(
        "Residual hidden layers beside the plain ones", {"DQN-X-res": "DQN-X", "SafeDQN-X-res": "SafeDQN-X"},
        _residual, (("DQN-X-res", "DQN-X"), ("SafeDQN-X-res", "SafeDQN-X")), "residual",
    ),
    "dueling": Variant(
        "A dueling DQN beside the plain one and SafeDQN", {"DQN-X-dueling": "DQN-X"},
        _dueling, (("DQN-X-dueling", "DQN-X"), ("SafeDQN-X", "DQN-X-dueling")), "dueling",
    ),
}  # fmt: skip
PLAIN_MODELS = ("DQN-X", "SafeDQN-X")


def study_specs(seeds: Sequence[int], budget: str | Budget = "default", variant: str = "residual") -> list[TrainSpec]:
    """The plain DQN-X and SafeDQN-X runs of the paper study and the variant's versions, on every seed."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown network variant {variant!r}; choose from {sorted(VARIANTS)}")
    base = dataclasses.replace(budgets()[budget] if isinstance(budget, str) else budget, seeds=tuple(seeds))
    plain = training_specs(base, models=PLAIN_MODELS, k_curves=False)
    changed = []
    for model, of in VARIANTS[variant].models.items():
        for spec in (s for s in plain if s.tags["model"] == of):
            changed.append(dataclasses.replace(
                VARIANTS[variant].change(spec), name=run_name(model, spec.seed), tags={**spec.tags, "model": model},
            ))  # fmt: skip
    return plain + changed


def run_study(specs: Sequence[TrainSpec], backend: Backend, results: str, scenarios: ScenarioSet = SCENARIOS,
              reps: int = 2000, variant: str = "residual", budget: str = "default") -> dict[str, Any]:  # fmt: skip
    """Train, evaluate every checkpoint that every run has, and compare the variant's pairs across seeds.

    :param budget: the budget's name, for the command line the Markdown gives.
    """
    backend.run(specs, results, "training")
    layout = ResultsLayout(results)
    seeds = sorted({spec.seed for spec in specs})
    chosen = VARIANTS[variant]
    models = [*PLAIN_MODELS, *chosen.models]
    checkpoints = [c for c in ("selected", "last") if all(os.path.exists(layout.checkpoint(s.name, c)) for s in specs)]
    compared = comparison.evaluate_and_compare(
        results, models, "DQN-X", backend, scenarios, checkpoints, seeds=seeds, reps=reps, pairs=list(chosen.pairs),
    )  # fmt: skip
    networks = {spec.tags["model"]: {"policy": spec.policy, **spec.hyperparameters["policy_kwargs"]} for spec in specs}
    output = {
        "scenarios": dataclasses.asdict(scenarios), "seeds": seeds, "models": models,
        "timesteps": sorted({spec.timesteps for spec in specs}), "networks": networks,
        "comparisons": compared["comparisons"], "evaluations": compared["evaluations"],
    }  # fmt: skip
    write_json(layout.output(f"{chosen.output}.json"), output)
    command = " ".join([
        "python -m experiments.networks --variant", variant, "--seeds", *map(str, seeds),
        *(["--budget", budget] if budget != "default" else []), "--results", results,
    ])  # fmt: skip
    pairs = ", ".join(f"{model} against {baseline}" for model, baseline in chosen.pairs)
    lines = [
        f"# {chosen.title}", "",
        f"{output['timesteps'][0]:,} transitions per run, seeds {seeds}, {scenarios.n} paired {scenarios.n_routes}-route "
        f"scenarios (seeds {scenarios.base_seed}+); networks: `{networks}`. Rates pool the episodes of every seed "
        f"[95% CI over episodes]; IQMs and probabilities of improvement ({pairs}) are rliable's across seeds. "
        f"Regenerate with `{command}`.", "",
    ]  # fmt: skip
    comparison.write_markdown(layout.output(f"{chosen.output}.md"), lines, output["comparisons"])
    return output


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.networks", description=__doc__.splitlines()[0])
    parser.add_argument("--variant", choices=sorted(VARIANTS), default="residual")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--budget", choices=sorted(budgets()), default="default")
    parser.add_argument("--results", default="results")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples of rliable's cross-seed intervals")
    add_backend_arguments(parser)
    args = parser.parse_args(argv)
    with backend_from_arguments(parser, args) as backend:
        run_study(study_specs(args.seeds, args.budget, args.variant), backend, args.results, reps=args.reps,
                  variant=args.variant, budget=args.budget)  # fmt: skip
    with open(ResultsLayout(args.results).output(f"{VARIANTS[args.variant].output}.md")) as f:
        print(f.read())


if __name__ == "__main__":
    main()
