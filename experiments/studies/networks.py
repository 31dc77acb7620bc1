"""Network variants beside the plain networks: residual hidden layers and a dueling DQN.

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

    python -m experiments networks [--variant residual|dueling] [--seeds 0 1] [--budget default|paper|smoke]
                                   [--results results]

Outputs in ``--results``: residual.{json,md} or dueling.{json,md}.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

from experiments.analysis.comparison import compare_evaluations, markdown_document
from experiments.jobs.records import CHECKPOINTS, ResultsLayout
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
from experiments.studies.study import Evidence, Phase, Plan, Study


def residual_policy_kwargs(algorithm: str, policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The plain network's ``policy_kwargs`` with residual hidden layers of the same sizes."""
    if algorithm == "SafeDQN":
        return {**policy_kwargs, "residual": True}
    return {
        **policy_kwargs,
        "net_arch": [],
        "features_extractor_class": "ResidualMlpExtractor",
        "features_extractor_kwargs": {"net_arch": list(policy_kwargs["net_arch"])},
    }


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
        "Residual hidden layers beside the plain ones",
        {"DQN-X-res": "DQN-X", "SafeDQN-X-res": "SafeDQN-X"},
        _residual,
        (("DQN-X-res", "DQN-X"), ("SafeDQN-X-res", "SafeDQN-X")),
        "residual",
    ),
    "dueling": Variant(
        "A dueling DQN beside the plain one and SafeDQN",
        {"DQN-X-dueling": "DQN-X"},
        _dueling,
        (("DQN-X-dueling", "DQN-X"), ("SafeDQN-X", "DQN-X-dueling")),
        "dueling",
    ),
}


def study_specs(seeds: Sequence[int], budget: str | Budget = "default", variant: str = "residual") -> list[TrainSpec]:
    """The plain DQN-X and SafeDQN-X runs of the paper study and the variant's versions, on every seed."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown network variant {variant!r}; choose from {sorted(VARIANTS)}")
    plain = training_specs(budget_of(budget, seeds), models=X_MODELS, k_curves=False)
    changed = []
    for model, of in VARIANTS[variant].models.items():
        for spec in (s for s in plain if s.tags["model"] == of):
            changed.append(
                dataclasses.replace(
                    VARIANTS[variant].change(spec),
                    name=run_name(model, spec.seed),
                    tags={**spec.tags, "model": model},
                )
            )
    return plain + changed


def markdown(output: Mapping[str, Any], variant: str, budget: str, results: str) -> str:
    """The variant's Markdown: its settings, the command that regenerates it, and the comparisons."""
    chosen = VARIANTS[variant]
    seeds, scenarios, networks = output["seeds"], output["scenarios"], output["networks"]
    command = " ".join(
        [
            "python -m experiments.networks --variant",
            variant,
            "--seeds",
            *map(str, seeds),
            *(["--budget", budget] if budget != "default" else []),
            "--results",
            results,
        ]
    )
    pairs = ", ".join(f"{model} against {baseline}" for model, baseline in chosen.pairs)
    lines = [
        f"# {chosen.title}",
        "",
        f"{output['timesteps'][0]:,} transitions per run, seeds {seeds}, {scenarios['n']} paired "
        f"{scenarios['n_routes']}-route "
        f"scenarios (seeds {scenarios['base_seed']}+); networks: `{networks}`. Rates pool the episodes of every seed "
        f"[95% CI over episodes]; IQMs and probabilities of improvement ({pairs}) are rliable's across seeds. "
        f"Regenerate with `{command}`.",
        "",
    ]
    return markdown_document(lines, output["comparisons"])


class NetworksStudy(Study):
    __doc__ = __doc__
    name = "networks"
    seeds = (0, 1)

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--variant", choices=sorted(VARIANTS), default="residual")
        add_budget_argument(parser, "default")
        add_reps_argument(parser)
        add_scenarios_argument(parser)

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        return study_specs(args.seeds, args.budget, args.variant)

    def models(self, args: argparse.Namespace) -> list[str]:
        return [*X_MODELS, *VARIANTS[args.variant].models]

    def checkpoints(self, args: argparse.Namespace) -> list[str]:
        """Every checkpoint that every run has."""
        layout, specs = ResultsLayout(args.results), self.training_specs(args)
        return [c for c in CHECKPOINTS if all(os.path.exists(layout.checkpoint(s.name, c)) for s in specs)]

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        chosen = comparison_runs(runs.values(), self.models(args), seeds=args.seeds)
        yield Phase("evaluation", comparison_specs(chosen, self.models(args), scenarios_of(args), self.checkpoints(args)))

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (f"{VARIANTS[args.variant].output}.json",)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        specs, chosen, models = self.training_specs(args), VARIANTS[args.variant], self.models(args)
        compared = compare_evaluations(
            evidence.evaluations, models, "DQN-X", self.checkpoints(args), pairs=list(chosen.pairs), reps=args.reps
        )
        networks = {spec.tags["model"]: {"policy": spec.policy, **spec.hyperparameters["policy_kwargs"]} for spec in specs}
        output = {
            "scenarios": dataclasses.asdict(scenarios_of(args)),
            "seeds": sorted({spec.seed for spec in specs}),
            "models": models,
            "timesteps": sorted({spec.timesteps for spec in specs}),
            "networks": networks,
            "comparisons": compared["comparisons"],
            "evaluations": compared["evaluations"],
        }
        return {f"{chosen.output}.json": output}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        output = outputs[f"{VARIANTS[args.variant].output}.json"]
        budget = args.budget if isinstance(args.budget, str) else args.budget.name
        return {f"{VARIANTS[args.variant].output}.md": markdown(output, args.variant, budget, str(args.results))}


STUDY = NetworksStudy()
