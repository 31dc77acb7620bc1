"""Does the safety head make the method less sensitive to how the reward is written? SafeDQN-X and a
DQN-X of the same dueling architecture, trained under five rewards and measured on one.

Two models, each trained at the default budget (800,000 transitions) on every seed under every design
of the training env's reward:

* SafeDQN-X-meanmargin5pct: SafeDQN-X with the library's default threshold rule, ``mean-margin:5%``
  (the threshold-rules study's runs under our reward, reused);
* DQN-X-dueling: DQN-X with SafeDQN's dueling head, the control (the networks study's dueling variant).

The designs (:data:`DESIGNS`), each ours with one reward parameter of FreeFlight changed:

* ``ours``: hyperparams/safedqn.yml's reward (the other studies' runs: the same names and specs);
* ``sparse``: the sparse goal, no progress shaping (``progress_reward`` 0);
* ``paperconflict``: the paper's conflict penalty, the env's -0.5 per env step in conflict;
* ``collisionx10``: the collision penalty times 10;
* ``goalx0.1``: the goal reward times 0.1.

Every finished run meets the env's default reward (the reward settings are dropped from the evaluation
env) on the same 1000 paired ten-route scenarios, at its selected and its last checkpoint. Per design,
SafeDQN-X is compared with DQN-X-dueling across seeds: per-seed values, rliable's IQM and probability of
improvement, and the exact permutation test. The sensitivity view takes, per model and seed, each design's
drop from ``ours`` (success lost, collisions gained: positive is worse) and tests whether SafeDQN-X's drops
are smaller than DQN-X-dueling's across seeds (rliable's probability of improvement and the exact
permutation test of the per-seed drops).

    python -m experiments reward_design [--seeds 0 1 2 3 4] [--designs sparse paperconflict collisionx10 goalx0.1]
                                        [--budget default|smoke] [--results results] [--processes 2]

Finished runs are skipped and interrupted ones resume. Outputs in ``--results``: reward_design.{json,md} and
figures/reward_design_success.png. The smoke budget's runs go to results-smoke/ (other settings, same names).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from freeflight import FreeFlightSettings

from experiments.analysis.comparison import compare_evaluations, markdown_table, significance
from experiments.analysis.formatting import percent, table
from experiments.figures.common import read_output
from experiments.figures.reward_design import figure_success
from experiments.jobs.records import CHECKPOINTS
from experiments.jobs.settings import REWARD_PARAMETERS
from experiments.jobs.specs import TrainSpec
from experiments.studies import safety_head
from experiments.studies.common import (
    TEST_SCENARIOS,
    Budget,
    add_budget_argument,
    add_reps_argument,
    add_scenarios_argument,
    budget_of,
    comparison_specs,
    run_name,
    scenarios_of,
)
from experiments.studies.paper import CPU_SECONDS_PER_MILLION
from experiments.studies.safety_head import DEFAULT_RULE_MODEL, DUELING
from experiments.studies.study import Evidence, MissingResults, Phase, Plan, Study
from sb3_safedqn.evaluation import HIGHER_IS_BETTER, cross_seed_statistics

#: The models, in the tables' order: SafeDQN-X with the default rule, and its control.
MODELS = (DEFAULT_RULE_MODEL, DUELING)
#: The budgets the study trains at (the paper budget's runs are another study's, in results/paper).
BUDGETS = ("default", "smoke")
#: The metrics of the sensitivity view; a drop is signed so that positive is worse under the design.
SENSITIVITY_METRICS = ("success_rate", "collision_rate")
OUTPUT = "reward_design"
#: FreeFlight's own reward (its settings' defaults): the evaluation reward, and what "ours" scales where the YAML sets nothing.
ENV_REWARD = {name: getattr(FreeFlightSettings(), name) for name in REWARD_PARAMETERS}


@dataclass(frozen=True)
class Design:
    """A reward of the training env: ours (the YAML's) with one reward parameter set, or scaled.

    :param label: what the tables call it.
    :param parameter: the reward parameter it changes (one of
        :data:`experiments.jobs.settings.REWARD_PARAMETERS`, which evaluation drops); None: ours as it is.
    :param value: the parameter's value.
    :param scale: or a factor on ours.
    """

    label: str
    parameter: str | None = None
    value: float | None = None
    scale: float | None = None

    def __post_init__(self) -> None:
        if self.parameter is None:
            if self.value is not None or self.scale is not None:
                raise ValueError(f"design {self.label!r} sets a value or a scale but names no reward parameter")
            return
        # Evaluation measures every model on the env's default reward by dropping these: another setting would leak into it.
        if self.parameter not in REWARD_PARAMETERS:
            raise ValueError(
                f"design {self.label!r}: {self.parameter!r} is not a reward parameter of FreeFlight; "
                f"choose from {REWARD_PARAMETERS}"
            )
        if (self.value is None) == (self.scale is None):
            raise ValueError(f"design {self.label!r} needs a value or a scale for {self.parameter!r}, not both or neither")

    def env_kwargs(self, ours: Mapping[str, Any]) -> dict[str, Any]:
        """The training env's settings: ``ours`` with this design's change.

        :param ours: our training env's settings (the YAML's, with the model's observation).
        """
        if self.parameter is None:
            return dict(ours)
        if self.value is not None:
            value = self.value
        else:
            assert self.scale is not None  # __post_init__: a value or a scale
            value = self.scale * ours.get(self.parameter, ENV_REWARD[self.parameter])
        return {**ours, self.parameter: float(value)}


#: Each design's name (run names: ``<model>-<design>-seed<n>``; ``ours`` keeps the other studies' names).
DESIGNS = {
    "ours": Design("our reward, hyperparams/safedqn.yml's"),
    "sparse": Design("the sparse goal: no progress shaping", "progress_reward", value=0.0),
    "paperconflict": Design(
        "the paper's conflict penalty (the env's)", "conflict_penalty", value=ENV_REWARD["conflict_penalty"]
    ),
    "collisionx10": Design("the collision penalty x10", "collision_penalty", scale=10.0),
    "goalx0.1": Design("the goal reward x0.1", "goal_reward", scale=0.1),
}
OURS = "ours"
#: The designs ``--designs`` picks from (ours is the reference, always trained).
CHANGED = tuple(name for name in DESIGNS if name != OURS)


def cell_name(model: str, design: str) -> str:
    """The stem of the run names of ``model`` under ``design``: the model's own under ours (the shared runs)."""
    if design not in DESIGNS:
        raise ValueError(f"unknown reward design {design!r}; choose from {list(DESIGNS)}")
    return model if design == OURS else f"{model}-{design}"


def reward_of(env_kwargs: Mapping[str, Any]) -> dict[str, float]:
    """Every reward parameter of an env with these settings (the env's default where they set none)."""
    return {name: float(env_kwargs.get(name, ENV_REWARD[name])) for name in REWARD_PARAMETERS}


def study_specs(
    seeds: Sequence[int], budget: str | Budget = "default", designs: Sequence[str] = tuple(DESIGNS)
) -> list[TrainSpec]:
    """Both models under every design on every seed, design by design (ours first, whatever ``designs`` says).

    Under ours they are the safety-head study's models at this budget: the networks study's dueling DQN, and
    its SafeDQN-X with the default rule (the threshold-rules study's runs at the default budget).

    :param seeds: the runs' seeds.
    :param budget: a name of :func:`experiments.studies.common.budgets` or a budget.
    :param designs: names of :data:`DESIGNS`.
    :raises ValueError: for an unknown design.
    """
    unknown = [design for design in designs if design not in DESIGNS]
    if unknown:
        raise ValueError(f"unknown reward designs {unknown}; choose from {list(DESIGNS)}")
    # The safety-head study's default-rule SafeDQN-X and DQN-X-dueling, at this budget: the same specs.
    shared = safety_head.study_specs(seeds, budget)
    ours = [spec for model in (DEFAULT_RULE_MODEL, DUELING) for spec in shared if spec.tags["model"] == model]
    specs = []
    for design in dict.fromkeys([OURS, *designs]):
        for spec in ours:
            model = spec.tags["model"]
            specs.append(
                dataclasses.replace(
                    spec,
                    name=run_name(cell_name(model, design), spec.seed),
                    env_kwargs=DESIGNS[design].env_kwargs(spec.env_kwargs),
                    tags={**spec.tags, "design": design},
                )
            )
    return specs


def finished_cells(
    specs: Sequence[TrainSpec], runs: Mapping[str, dict[str, Any]]
) -> tuple[dict[str, dict[str, list[dict[str, Any]]]], list[str]]:
    """The designs whose runs of both models have finished on every seed (design -> model -> run records,
    each with its ``model``), and the names of the runs not finished yet."""
    cells: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for spec in specs:
        cells.setdefault(spec.tags["design"], {}).setdefault(spec.tags["model"], [])
    missing = [spec.name for spec in specs if spec.name not in runs]
    for spec in specs:
        if spec.name in runs:
            # The threshold-rules study's runs call their model SafeDQN-X: the study's name is the spec's.
            cells[spec.tags["design"]][spec.tags["model"]].append({**runs[spec.name], "model": spec.tags["model"]})
    complete = {
        design: models
        for design, models in cells.items()
        if not any(spec.name in missing for spec in specs if spec.tags["design"] == design)
    }
    return complete, missing


def _drop(metric: str, ours: float, design: float) -> float:
    return ours - design if metric in HIGHER_IS_BETTER else design - ours


def sensitivity(comparisons: Mapping[str, Mapping[str, Any]], reps: int = 2000) -> dict[str, Any]:
    """Each design's drop from ours per model and seed, and whether SafeDQN-X's drops are smaller than the
    control's across seeds, at each checkpoint: checkpoint -> design -> metric -> the drops and the test.

    A drop is ours minus the design for success and the design minus ours for collisions (positive: worse
    under the design), between the runs of the same seed. rliable's probability of improvement and the exact
    permutation test are over the per-seed drops, lower being better ("SafeDQN-X's drop is smaller").

    :param comparisons: design -> checkpoint -> :func:`experiments.analysis.comparison.compare` output.
    :param reps: bootstrap resamples of rliable's intervals.
    """
    output: dict[str, Any] = {}
    if OURS not in comparisons:
        return output
    for checkpoint, reference in comparisons[OURS].items():
        for design, by_checkpoint in comparisons.items():
            if design == OURS or checkpoint not in by_checkpoint:
                continue
            for metric in SENSITIVITY_METRICS:
                models: dict[str, Any] = {}
                for model in MODELS:
                    base, changed = reference["models"][model], by_checkpoint[checkpoint]["models"][model]
                    ours_values = dict(zip(base["seeds"], base["per_seed"][metric], strict=True))
                    design_values = dict(zip(changed["seeds"], changed["per_seed"][metric], strict=True))
                    seeds = sorted(set(ours_values) & set(design_values))
                    models[model] = {
                        "seeds": seeds,
                        "ours": [ours_values[s] for s in seeds],
                        "design": [design_values[s] for s in seeds],
                        "drops": [_drop(metric, ours_values[s], design_values[s]) for s in seeds],
                    }
                name = f"{metric}_drop"
                statistics = cross_seed_statistics(
                    {model: {name: entry["drops"]} for model, entry in models.items()},
                    [name],
                    comparisons=[MODELS],
                    higher_is_better={name: False},
                    reps=reps,
                )
                for model, entry in models.items():
                    estimate = statistics.iqm[model][name]
                    entry["iqm"] = {"point": estimate.value, "low": estimate.low, "high": estimate.high}
                improvement = statistics.improvement(*MODELS, name)
                output.setdefault(checkpoint, {}).setdefault(design, {})[metric] = {
                    "models": models,
                    "probability": improvement.probability.value,
                    "ci": [improvement.probability.low, improvement.probability.high],
                    "runs": list(improvement.runs),
                    "difference": improvement.test.difference,
                    "p_smaller": improvement.test.p_better,
                    "p_two_sided": improvement.test.p_two_sided,
                    "testable": improvement.testable,
                }
    return output


def _points(values: Sequence[float]) -> str:
    return ", ".join(f"{100 * v:+.1f}" for v in values)


def _rates(values: Sequence[float | None]) -> str:
    return ", ".join(percent(v) for v in values)


def overview_markdown(output: Mapping[str, Any]) -> list[str]:
    """Per checkpoint, design and model: the per-seed success, collision and max-step rates, and their IQMs."""
    lines: list[str] = []
    for checkpoint in CHECKPOINTS:
        rows = []
        for design, by_checkpoint in output["comparisons"].items():
            if checkpoint not in by_checkpoint:
                continue
            for model, entry in by_checkpoint[checkpoint]["models"].items():
                iqm = entry["iqm"]
                rows.append(
                    [
                        design,
                        model,
                        ", ".join(map(str, entry["seeds"])),
                        *(_rates(entry["per_seed"][name]) for name in ("success_rate", "collision_rate", "max_step_rate")),
                        *(
                            percent(iqm[name]["point"]) if name in iqm else "n/a"
                            for name in ("success_rate", "collision_rate")
                        ),
                    ]
                )
        if rows:
            header = ["design", "model", "seeds", "success", "collisions", "max-step", "IQM success", "IQM collisions"]
            lines += [f"### Per seed, {checkpoint} checkpoint", "", *table(header, rows), ""]
    return lines


def sensitivity_markdown(views: Mapping[str, Any]) -> list[str]:
    """The sensitivity tables: each design's per-seed drops from ours per model, and the test of SafeDQN-X's
    drops against the control's."""
    safe, control = MODELS
    lines = [
        "## Sensitivity: each design's drop from ours",
        "",
        "Per seed, in percentage points: success lost (ours minus the design) and collisions gained (the design minus "
        "ours), positive being worse under the design; IQM over seeds [stratified bootstrap]. P(smaller): rliable's "
        f"probability that a seed of {safe} drops less than one of {control}, with its interval over seeds; exact p: "
        "the permutation test of the per-seed drops, one-sided for the claim that SafeDQN-X drops less, and two-sided.",
        "",
    ]
    header = [
        "design",
        "metric",
        f"{safe} drops",
        "IQM",
        f"{control} drops",
        "IQM",
        "P(smaller)",
        "95% CI",
        "exact p (smaller)",
        "two-sided",
        "significant",
    ]
    for checkpoint, by_design in views.items():
        rows = []
        for design, by_metric in by_design.items():
            for metric, view in by_metric.items():
                cells = [design, metric.removesuffix("_rate")]
                for model in MODELS:
                    iqm = view["models"][model]["iqm"]
                    cells += [
                        _points(view["models"][model]["drops"]),
                        f"{100 * iqm['point']:+.1f} [{100 * iqm['low']:+.1f}, {100 * iqm['high']:+.1f}]",
                    ]
                low, high = view["ci"]
                cells += [
                    f"{view['probability']:.2f}",
                    f"[{low:.2f}, {high:.2f}]",
                    f"{view['p_smaller']:.3g}",
                    f"{view['p_two_sided']:.3g}",
                    significance(view["p_two_sided"], view["testable"], view["runs"]),
                ]
                rows.append(cells)
        lines += [f"### {checkpoint.capitalize()} checkpoint", "", *table(header, rows), ""]
    return lines


def _command(output: Mapping[str, Any], results: str) -> str:
    designs = [design for design in output["designs"] if design != OURS]
    return " ".join(
        [
            "python -m experiments reward_design --seeds",
            *map(str, output["seeds"]),
            *(["--designs", *designs] if designs != list(CHANGED) else []),
            *(["--budget", output["budget"]] if output["budget"] != "default" else []),
            *(["--scenarios", str(output["scenarios"]["n"])] if output["scenarios"]["n"] != TEST_SCENARIOS.n else []),
            "--results",
            results,
        ]
    )


def markdown(output: Mapping[str, Any], results: str) -> str:
    """reward_design.md, from reward_design.json alone: the settings, the command that regenerates it, the
    per-seed rates, the comparisons per design and the sensitivity view.

    :param output: the saved JSON.
    :param results: the results folder the command names.
    """
    scenarios = output["scenarios"]
    rewards = [
        [design, entry["label"], *(f"{entry['reward'][name]:g}" for name in REWARD_PARAMETERS)]
        for design, entry in output["designs"].items()
    ]
    rewards.append(["evaluation", "the env's default", *(f"{output['evaluation_reward'][n]:g}" for n in REWARD_PARAMETERS)])
    lines = [
        "# Reward design: is SafeDQN-X less sensitive to how the reward is written than a DQN-X with the same dueling head?",
        "",
        f"{output['timesteps']:,} transitions per run (the {output['budget']} budget), seeds {output['seeds']}; models "
        f"{', '.join(output['models'])}. Each design changes one reward parameter of the training env from ours; every "
        f"run is measured on the env's default reward, on the same {scenarios['n']} paired {scenarios['n_routes']}-route "
        f"scenarios (seeds {scenarios['base_seed']}+), at its selected and its last checkpoint. Regenerate with "
        f"`{_command(output, results)} --stages table`.",
        "",
        *table(["reward", "what it is", *REWARD_PARAMETERS], rewards),
        "",
        *(
            [f"Not finished yet (their designs are not reported): {', '.join(output['not_finished'])}.", ""]
            if output["not_finished"]
            else []
        ),
        "## Rates per seed",
        "",
        *overview_markdown(output),
        *sensitivity_markdown(output["sensitivity"]),
        "## Per design: SafeDQN-X against DQN-X-dueling across seeds",
        "",
    ]
    for design, by_checkpoint in output["comparisons"].items():
        for checkpoint, comparison in by_checkpoint.items():
            lines.append(
                markdown_table(comparison, f"{design}: {output['designs'][design]['label']}, {checkpoint} checkpoint")
            )
    return "\n".join(lines) + "\n"


class RewardDesignStudy(Study):
    __doc__ = __doc__
    name = "reward_design"
    seeds = (0, 1, 2, 3, 4)

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--designs",
            nargs="+",
            choices=list(CHANGED),
            default=list(CHANGED),
            help=f"the reward designs beside ours, which is always trained (default: {' '.join(CHANGED)})",
        )
        add_budget_argument(parser, "default", BUDGETS)
        add_reps_argument(parser)
        add_scenarios_argument(parser)

    def epilog(self) -> str:
        specs = study_specs(self.seeds or ())
        seconds = sum(spec.timesteps / 1e6 * CPU_SECONDS_PER_MILLION[spec.algorithm] for spec in specs)
        return (
            f"cost at the default budget and seeds: {len(specs)} runs of {specs[0].timesteps:,} transitions, about "
            f"{seconds / 3600:.1f} CPU-hours of training at one torch thread per job (docs/scaling.md), less the runs "
            "that --results already holds (ours: the threshold-rules and networks studies' runs), which are skipped"
        )

    def default_results(self, args: argparse.Namespace) -> str:
        # The smoke budget's runs have other settings than the default budget's under the same names: they go elsewhere.
        return "results-smoke" if args.budget == "smoke" else "results"

    def check(self, parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
        repeated = sorted({seed for seed in args.seeds if args.seeds.count(seed) > 1})
        if repeated:
            parser.error(f"--seeds names seeds {repeated} more than once")
        if not 1 <= args.scenarios <= TEST_SCENARIOS.n:
            parser.error(
                f"--scenarios must be between 1 and {TEST_SCENARIOS.n} (the paired test scenarios), got {args.scenarios}"
            )
        if args.reps < 1:
            parser.error(f"--reps must be at least 1, got {args.reps}")
        try:
            self.training_specs(args)
        except ValueError as error:
            parser.error(str(error))

    def designs(self, args: argparse.Namespace) -> list[str]:
        return list(dict.fromkeys([OURS, *args.designs]))

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        return study_specs(args.seeds, args.budget, self.designs(args))

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        cells, _ = finished_cells(self.training_specs(args), runs)
        if not cells:
            raise MissingResults(f"{args.results} holds no design whose runs have all finished: train them first")
        for design, models in cells.items():
            specs = comparison_specs([r for m in MODELS for r in models[m]], MODELS, scenarios_of(args), CHECKPOINTS)
            yield Phase(design, [dataclasses.replace(s, tags={**s.tags, "design": design}) for s in specs], key=design)

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (f"{OUTPUT}.json",)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        specs = self.training_specs(args)
        _, missing = finished_cells(specs, evidence.runs)
        budget = budget_of(args.budget, args.seeds)
        comparisons = {
            phase.key: compare_evaluations(records, MODELS, DUELING, CHECKPOINTS, pairs=[MODELS], reps=args.reps)
            for phase, records in evidence.phases
        }
        output = {
            "scenarios": dataclasses.asdict(scenarios_of(args)),
            "seeds": sorted(args.seeds),
            "budget": budget.name,
            "timesteps": budget.timesteps,
            "models": list(MODELS),
            "designs": {
                design: {
                    "label": DESIGNS[design].label,
                    "parameter": DESIGNS[design].parameter,
                    "reward": reward_of(next(s.env_kwargs for s in specs if s.tags["design"] == design)),
                }
                for design in self.designs(args)
            },
            "evaluation_reward": dict(ENV_REWARD),
            "not_finished": missing,
            "comparisons": {design: compared["comparisons"] for design, compared in comparisons.items()},
            "sensitivity": sensitivity({d: c["comparisons"] for d, c in comparisons.items()}, args.reps),
            "evaluations": [e for compared in comparisons.values() for e in compared["evaluations"]],
        }
        return {f"{OUTPUT}.json": output}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {f"{OUTPUT}.md": markdown(outputs[f"{OUTPUT}.json"], str(args.results))}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        output = read_output(str(args.results), f"{OUTPUT}.json")
        path = figure_success(output, str(args.results), MODELS, f"{OUTPUT}_success.png") if output else None
        if path is None:
            raise MissingResults(f"{args.results} has no {OUTPUT}.json with a compared design to draw the figure from")
        return [path]


STUDY = RewardDesignStudy()
