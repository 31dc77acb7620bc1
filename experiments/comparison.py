"""Comparing models across seeds: the per-seed metrics of paired evaluations, rliable's interquartile
means and probability of improvement, and one Markdown table, shared by the research studies.

Every study evaluates each (model, seed) on the same paired scenarios, so each row of a comparison
is one model and each cell an aggregate over its seeds. Two kinds of uncertainty are reported:

* across seeds (what a claim about a training method needs): rliable's interquartile mean with a
  stratified bootstrap interval over runs, and the probability of improvement P(model > baseline)
  with its interval (:func:`sb3_safedqn.evaluation.cross_seed_statistics`);
* across scenarios, for the pooled rates: the 95% bootstrap interval over the pooled episodes of all
  seeds (:func:`sb3_safedqn.evaluation.summarize`), as Table 1 reports it.

With 2-3 seeds the stratified bootstrap over runs has very few distinct resamples, so its intervals
are coarse; the tables say how many seeds each row has.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

#: The metrics every comparison reports, with their Markdown labels and whether they are percentages.
METRICS = (
    ("collision_rate", "collisions", True),
    ("conflict_rate", "conflicts", True),
    ("success_rate", "success", True),
    ("max_step_rate", "max-step", True),
    ("mean_steps", "steps to goal", False),
)
#: Metrics the probability of improvement is computed for.
COMPARED = ("collision_rate", "conflict_rate", "success_rate", "max_step_rate")


def pooled_metrics(evaluations: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The metrics of the episodes of all ``evaluations`` pooled (each must keep its episodes)."""
    from sb3_safedqn.evaluation import EpisodeRecords, summarize

    pooled = EpisodeRecords()
    for evaluation in evaluations:
        if "records" not in evaluation:
            raise ValueError(f"evaluation of {evaluation.get('name')!r} kept no episodes (EvalSpec.keep_episodes)")
        for key, values in evaluation["records"].items():
            getattr(pooled, key).extend(values)
    return summarize(pooled).as_dict()


def compare(
    groups: Mapping[str, Sequence[Mapping[str, Any]]],
    comparisons: Sequence[tuple[str, str]] = (),
    reps: int = 2000,
) -> dict[str, Any]:
    """Per-seed metrics, pooled metrics, IQMs and probabilities of improvement for several models.

    :param groups: for each model label, its evaluation records (one per seed, with ``metrics`` and,
        for the pooled rates, ``records``).
    :param comparisons: ``(model, baseline)`` pairs.
    :param reps: bootstrap resamples of rliable's intervals.
    :return: JSON data: ``models`` (label -> seeds, per_seed, pooled, iqm) and ``improvements``.
    """
    from sb3_safedqn.evaluation import cross_seed_statistics

    per_seed = {label: [e["metrics"] for e in evaluations] for label, evaluations in groups.items()}
    metrics = [name for name, _, _ in METRICS if all(_finite(m.get(name)) for runs in per_seed.values() for m in runs)]
    statistics = cross_seed_statistics(per_seed, metrics, comparisons=comparisons, reps=reps)
    models = {}
    for label, evaluations in groups.items():
        models[label] = {
            "seeds": [e.get("seed") for e in evaluations],
            "runs": [e.get("name") for e in evaluations],
            "per_seed": {name: [m.get(name) for m in per_seed[label]] for name, _, _ in METRICS},
            "pooled": pooled_metrics(evaluations) if all("records" in e for e in evaluations) else None,
            "iqm": {name: _interval(statistics.iqm[label][name]) for name in metrics},
        }
    improvements = [
        {
            "model": item.model,
            "baseline": item.baseline,
            "metric": item.metric,
            "probability": item.probability.value,
            "ci": [item.probability.low, item.probability.high],
            "runs": list(item.runs),
            "p_two_sided": item.test.p_two_sided,
            "testable": item.testable,
            "significant": bool(item.significant),
        }
        for item in statistics.improvements
        if item.metric in COMPARED
    ]
    return {"models": models, "improvements": improvements}


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def _interval(estimate: Any) -> dict[str, float]:
    return {"point": float(estimate.value), "low": float(estimate.low), "high": float(estimate.high)}


def markdown_table(comparison: Mapping[str, Any], title: str | None = None) -> str:
    """The comparison as Markdown: one row per model (pooled rate [95% CI over episodes], IQM over seeds,
    per-seed values), then the probabilities of improvement."""
    lines = [f"### {title}", ""] if title else []
    lines += [
        "| model | seeds | " + " | ".join(label for _, label, _ in METRICS) + " |",
        "|---|---|" + "---|" * len(METRICS),
    ]
    for label, model in comparison["models"].items():
        cells = [label, str(len(model["seeds"]))]
        for name, _, percent in METRICS:
            cells.append(_cell(model, name, percent))
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Each cell: the rate over the pooled episodes of all seeds [95% bootstrap interval over episodes]; "
        "IQM over seeds [stratified bootstrap]; per-seed values.",
    ]
    if comparison["improvements"]:
        lines += ["", "| model | baseline | metric | P(model better) | 95% CI | significant |", "|---|---|---|---|---|---|"]
        for item in comparison["improvements"]:
            low, high = item["ci"]
            lines.append(
                f"| {item['model']} | {item['baseline']} | {item['metric']} | {item['probability']:.2f} | "
                f"[{low:.2f}, {high:.2f}] | {_significance(item, comparison['models'])} |"
            )
    return "\n".join(lines) + "\n"


def write_markdown(path: str, header: Sequence[str], sections: Mapping[str, Mapping[str, Any]]) -> None:
    """A study's Markdown: its ``header`` lines, then one :func:`markdown_table` per section (title -> comparison)."""
    lines = [*header, *(markdown_table(result, title) for title, result in sections.items())]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def _significance(item: Mapping[str, Any], models: Mapping[str, Any]) -> str:
    """"yes" or "no" by the exact permutation test over seeds (two-sided, 5%); "not testable at 5%" where the
    seed counts cannot reach p < 0.05 (3 seeds against 3, say), whatever the bootstrap interval says."""
    runs = item.get("runs") or [len(models[item[name]]["seeds"]) for name in ("model", "baseline")]
    if "testable" in item:
        testable = item["testable"]
    else:  # a comparison saved before the permutation test: the smallest two-sided p of its seed counts
        testable = 2 / math.comb(sum(runs), runs[0]) < 0.05
    if not testable:
        return f"not testable at 5% ({runs[0]} vs {runs[1]} seeds)"
    return "yes" if item["significant"] else "no"


def percent(value: Any, ci: Sequence[float] | None = None) -> str:
    """A rate as a percentage with one decimal, and its interval if given; ``n/a`` for a missing or NaN value."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{100 * value:.1f}%" + (f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else "")


def _cell(model: Mapping[str, Any], name: str, percent: bool) -> str:
    def fmt(value: float | None, digits: int = 1) -> str:
        if value is None or not math.isfinite(value):
            return "n/a"
        return f"{100 * value:.{digits + (1 if name == 'conflict_rate' else 0)}f}" if percent else f"{value:.0f}"

    pooled = model["pooled"]
    parts = []
    if pooled is not None and pooled.get(name) is not None:
        ci = pooled.get("ci", {}).get(name)
        text = fmt(pooled[name]) + ("%" if percent else "")
        if ci:
            text += f" [{fmt(ci[0])}, {fmt(ci[1])}]"
        parts.append(text)
    if name in model["iqm"]:
        iqm = model["iqm"][name]
        parts.append(f"IQM {fmt(iqm['point'])} [{fmt(iqm['low'])}, {fmt(iqm['high'])}]")
    parts.append("(" + ", ".join(fmt(v) for v in model["per_seed"][name]) + ")")
    return "<br>".join(parts)


def evaluate_and_compare(
    results: str,
    models: Sequence[str],
    baseline: str,
    backend: Any,
    scenarios: Any = None,
    checkpoints: Sequence[str] = ("selected", "last"),
    attack: Any = None,
    seeds: Sequence[int] | None = None,
    certify_epsilon: float | None = None,
    reps: int = 2000,
    n_envs: int | None = None,
    run_stems: Mapping[str, str] | None = None,
    pairs: Sequence[tuple[str, str]] | None = None,
) -> dict[str, Any]:
    """Evaluate every finished run of ``models`` in ``results`` on the same paired ten-route scenarios,
    and compare each model with ``baseline`` across seeds, for each checkpoint.

    :param results: the results folder holding ``runs/<run>.json`` and the checkpoints.
    :param models: the model names (the runs' ``model`` field), ``baseline`` among them.
    :param baseline: the model every other one is compared with.
    :param backend: an :mod:`experiments.runner` backend.
    :param scenarios: a :class:`~experiments.specs.ScenarioSet` (default: 1000 scenarios, 10 routes, seeds from 200,000).
    :param checkpoints: which checkpoints of each run to evaluate.
    :param attack: an :class:`~experiments.specs.AttackSpec` to evaluate under, or None for clean
        evaluations. Its ``target`` is ignored: every model meets every target it has (DQN only
        ``"total"``; SafeDQN ``"goal"``, ``"safety"`` and ``"total"``), and each model is compared
        under the target that gave it the most collisions over all its seeds (the strongest attack
        found, not the most convenient).
    :param seeds: only the runs of these seeds (default: every finished seed).
    :param certify_epsilon: also record each evaluation's certified rate at this radius (``EvalSpec.certify_epsilon``).
    :param reps: bootstrap resamples of rliable's intervals (:func:`compare`).
    :param n_envs: envs of each evaluation (default: ``EvalSpec``'s).
    :param run_stems: model -> the stem of its runs' names (``<stem>-seed<n>``), for a model whose runs
        another study named (default: the model's own name, and its runs' ``model`` field).
    :param pairs: the (model, baseline) pairs compared (default: every model against ``baseline``).
    :return: ``{"scenarios": ..., "comparisons": {checkpoint: compare(...)}, "evaluations": [...]}``
        (with an attack, also ``"strongest_target"``: model -> checkpoint -> target).
    """
    import dataclasses

    from experiments.records import ResultsLayout, record_algorithm
    from experiments.specs import ScenarioSet, evaluation_of

    if baseline not in models:
        raise ValueError(f"baseline {baseline!r} is not among the models {list(models)}")
    scenarios = scenarios or ScenarioSet(1000, 10, 200_000)
    # Only the runs named <stem>-seed<n>: not the k-curves or a study's variants of a model.
    stems = {(run_stems or {}).get(model, model): model for model in models}
    runs = []
    for record in ResultsLayout(results).run_records():
        stem = record["name"].rsplit("-seed", 1)[0]
        model = stems.get(stem)
        if model is None or record["name"] != f"{stem}-seed{record['seed']}":
            continue
        if seeds is not None and record["seed"] not in seeds:
            continue
        # A model's own runs carry its name; another study's runs (an alias) carry that study's.
        if model != stem or record["model"] == model:
            runs.append({**record, "model": model})
    missing = [model for model in models if not any(record["model"] == model for record in runs)]
    if missing:
        raise ValueError(f"no finished run of {missing} in {results}/runs")
    def targets(record: dict[str, Any]) -> Sequence[Any]:
        if attack is None:
            return [None]
        algorithm = record_algorithm(record)
        names = ("goal", "safety", "total") if algorithm.split(":")[-1].endswith("SafeDQN") else ("total",)
        return [dataclasses.replace(attack, target=name) for name in names]

    def tags(record: dict[str, Any], target: Any) -> dict[str, Any]:
        return {"model": record["model"], "seed": record["seed"], "target": None if target is None else target.target}

    specs = [
        evaluation_of(record, scenarios.n_routes, scenarios, checkpoint=checkpoint, keep_episodes=True, attack=target,
                      tags=tags(record, target), certify_epsilon=certify_epsilon,
                      **({} if n_envs is None else {"n_envs": n_envs}))  # fmt: skip
        for record in sorted(runs, key=lambda r: (list(models).index(r["model"]), r["seed"]))
        for checkpoint in checkpoints
        for target in targets(record)
    ]
    evaluations = backend.run(specs, results, "evaluation")
    output: dict[str, Any] = {"scenarios": dataclasses.asdict(scenarios), "comparisons": {}}
    if attack is not None:
        output["attack"] = dataclasses.asdict(attack)
        output["strongest_target"] = {}
    for checkpoint in checkpoints:
        groups = {}
        for model in models:
            mine = [e for e in evaluations if e["checkpoint"] == checkpoint and e["model"] == model]
            if attack is not None:
                by_target: dict[str, list[dict[str, Any]]] = {}
                for e in mine:
                    by_target.setdefault(e["target"], []).append(e)
                strongest = max(by_target, key=lambda t: pooled_metrics(by_target[t])["collision_rate"])
                output["strongest_target"].setdefault(model, {})[checkpoint] = strongest
                mine = by_target[strongest]
            groups[model] = mine
        compared = pairs if pairs is not None else [(model, baseline) for model in models if model != baseline]
        output["comparisons"][checkpoint] = compare(groups, compared, reps=reps)
    output["evaluations"] = [{k: v for k, v in e.items() if k != "records"} for e in evaluations]
    return output


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m experiments.comparison --results results/paper --models DQN-X SafeDQN-X --baseline DQN-X``"""
    import argparse
    import os

    from experiments.cli import add_backend_arguments, backend_from_arguments
    from experiments.records import ResultsLayout, write_json

    parser = argparse.ArgumentParser(
        prog="python -m experiments.comparison",
        description="Evaluate finished runs on 1000 paired ten-route scenarios and compare the models across seeds.",
    )
    parser.add_argument("--results", default="results")
    parser.add_argument("--models", nargs="+", required=True)
    parser.add_argument("--baseline", required=True)
    parser.add_argument("--name", default="comparison", help="output file stem in --results (<name>.json, <name>.md)")
    parser.add_argument("--routes", type=int, default=10, help="routes of the 1000 paired scenarios (default: 10)")
    parser.add_argument("--attack-epsilon", type=float, default=None, help="evaluate under an attack on every decision")
    parser.add_argument("--perturbation", choices=["fgsm", "pgd"], default="fgsm")
    add_backend_arguments(parser)
    args = parser.parse_args(argv)
    from experiments.figures import figure_learning_curves
    from experiments.specs import AttackSpec, ScenarioSet

    scenarios = ScenarioSet(1000, args.routes, 200_000)
    attack = None
    if args.attack_epsilon is not None:
        attack = AttackSpec(args.attack_epsilon, "always", "total", perturbation=args.perturbation)
    with backend_from_arguments(parser, args) as backend:
        output = evaluate_and_compare(args.results, args.models, args.baseline, backend, scenarios, attack=attack)
    curves = attack is None and args.routes == 10  # the validation curves do not depend on the evaluation's settings
    if curves:
        os.makedirs(ResultsLayout(args.results).figures, exist_ok=True)
        figure_learning_curves(args.results, tuple(args.models), f"{args.name}_curves.png")
    layout = ResultsLayout(args.results)
    write_json(layout.output(f"{args.name}.json"), output)
    seeds = sorted({e["seed"] for e in output["evaluations"]})
    lines = [
        f"# {' vs '.join(args.models)}",
        "",
        f"Runs of `{args.results}`, seeds {seeds}; every model on the same {output['scenarios']['n']} paired scenarios "
        f"with {output['scenarios']['n_routes']} routes (seeds from {output['scenarios']['base_seed']}). "
        "Regenerate with `python -m experiments.comparison "
        f"--results {args.results} --models {' '.join(args.models)} --baseline {args.baseline} --name {args.name}"
        + (f" --routes {args.routes}" if args.routes != 10 else "")
        + (f" --attack-epsilon {args.attack_epsilon} --perturbation {args.perturbation}" if attack is not None else "")
        + "`.",
        "",
    ]
    if curves:
        lines += [f"Training curves (validation): `figures/{args.name}_curves.png`.", ""]
    if attack is not None:
        lines += [
            f"Under {args.perturbation.upper()} at epsilon {args.attack_epsilon} on every decision; each model under the "
            f"target that gave it the most collisions: {output['strongest_target']}.",
            "",
        ]
    for checkpoint, result in output["comparisons"].items():
        lines.append(markdown_table(result, f"{checkpoint} checkpoint"))
    with open(layout.output(f"{args.name}.md"), "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
