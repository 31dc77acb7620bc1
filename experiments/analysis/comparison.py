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

from sb3_safedqn.evaluation import (
    ALPHA,
    HIGHER_IS_BETTER,
    EpisodeRecords,
    PermutationTest,
    cross_seed_statistics,
    permutation_test,
    summarize,
)  # fmt: skip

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
        lines += [
            "",
            "| model | baseline | metric | P(model better) | 95% CI over seeds | exact p (two-sided, seeds) | significant |",
            "|---|---|---|---|---|---|---|",
        ]
        for item in comparison["improvements"]:
            low, high = item["ci"]
            test = seed_test(item, comparison["models"])
            verdict = significance(test.p_two_sided, test.testable(ALPHA), _runs(item, comparison["models"]))
            lines.append(
                f"| {item['model']} | {item['baseline']} | {item['metric']} | {item['probability']:.2f} | "
                f"[{low:.2f}, {high:.2f}] | {test.p_two_sided:.3g} | {verdict} |"
            )
        lines += [
            "",
            "P(model better): rliable's probability of improvement over seeds, with its stratified-bootstrap interval; "
            "with complete separation of few seeds that interval collapses to [1.00, 1.00], which is no significance. "
            "Significance comes from the exact permutation test of the per-seed values (every split of the seeds): "
            f'p < {ALPHA:g}, or "not testable" where the seed counts cannot reach it.',
        ]
    return "\n".join(lines) + "\n"


def markdown_document(header: Sequence[str], sections: Mapping[str, Mapping[str, Any]]) -> str:
    """A study's Markdown: its ``header`` lines, then one :func:`markdown_table` per section (title -> comparison)."""
    lines = [*header, *(markdown_table(result, title) for title, result in sections.items())]
    return "\n".join(lines) + "\n"


def seed_test(item: Mapping[str, Any], models: Mapping[str, Any]) -> PermutationTest:
    """The exact permutation test of one improvement, from the per-seed values its comparison saved."""
    metric = item["metric"]
    model, baseline = (models[item[name]]["per_seed"][metric] for name in ("model", "baseline"))
    return permutation_test(model, baseline, higher_is_better=metric in HIGHER_IS_BETTER)


def _runs(item: Mapping[str, Any], models: Mapping[str, Any]) -> list[int]:
    return list(item.get("runs") or [len(models[item[name]]["seeds"]) for name in ("model", "baseline")])


def significance(p_two_sided: float, testable: bool, runs: Sequence[int]) -> str:
    """The tables' "significant" cell: "yes" or "no" by an exact test's two-sided p (5%); "not testable at 5%
    (n vs m seeds)" where the seed counts cannot reach p < 0.05."""
    if not testable:
        return f"not testable at {100 * ALPHA:g}% ({runs[0]} vs {runs[1]} seeds)"
    return "yes" if p_two_sided < ALPHA else "no"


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


def strongest_targets(evaluations: Sequence[Mapping[str, Any]]) -> tuple[str, list[Mapping[str, Any]]]:
    """The attack target whose evaluations (one model's, every seed) have the most collisions pooled, and them.

    The first such target wins a tie, in the order the evaluations came."""
    by_target: dict[str, list[Mapping[str, Any]]] = {}
    for evaluation in evaluations:
        by_target.setdefault(evaluation["target"], []).append(evaluation)
    strongest = max(by_target, key=lambda target: pooled_metrics(by_target[target])["collision_rate"])
    return strongest, by_target[strongest]


def compare_evaluations(
    evaluations: Sequence[Mapping[str, Any]],
    models: Sequence[str],
    baseline: str,
    checkpoints: Sequence[str],
    attacked: bool = False,
    pairs: Sequence[tuple[str, str]] | None = None,
    reps: int = 2000,
) -> dict[str, Any]:
    """Compare the evaluated models across seeds, for each checkpoint (the records of
    :func:`experiments.studies.common.comparison_specs`, tagged with ``model``, ``seed`` and ``target``).

    :param evaluations: the evaluation records, with their episodes.
    :param models: the models, in the table's order.
    :param baseline: the model every other one is compared with (default pairs).
    :param checkpoints: the checkpoints evaluated.
    :param attacked: whether the evaluations are under attack; each model is then compared under the
        target that gave it the most collisions over all its seeds (the strongest attack found).
    :param pairs: the (model, baseline) pairs compared (default: every model against ``baseline``).
    :param reps: bootstrap resamples of rliable's intervals (:func:`compare`).
    :return: ``{"comparisons": {checkpoint: compare(...)}, "evaluations": [...]}`` (the records without their
        episodes), and with an attack ``"strongest_target"``: model -> checkpoint -> target.
    """
    output: dict[str, Any] = {"comparisons": {}}
    if attacked:
        output["strongest_target"] = {}
    for checkpoint in checkpoints:
        groups = {}
        for model in models:
            mine: list[Mapping[str, Any]] = [e for e in evaluations if e["checkpoint"] == checkpoint and e["model"] == model]
            if attacked:
                strongest, mine = strongest_targets(mine)
                output["strongest_target"].setdefault(model, {})[checkpoint] = strongest
            groups[model] = mine
        compared = pairs if pairs is not None else [(model, baseline) for model in models if model != baseline]
        output["comparisons"][checkpoint] = compare(groups, compared, reps=reps)
    output["evaluations"] = [{k: v for k, v in e.items() if k != "records"} for e in evaluations]
    return output
