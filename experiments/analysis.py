"""results/analysis.md, regenerated from the studies' data: every statistical claim of the paper,
marked from the numbers across seeds (issue 15).

Each claim is tested on every piece of evidence that has it: the threshold-rule study's mean-rule
runs (default budget, 3 seeds, 1000 ten-route scenarios; ``threshold_rules.json``) and the paper
budget's comparisons (3 seeds, 1000 scenarios: the X models and the 10-route ones on ten routes,
``paper/paper_budget_x.json`` and ``paper_budget_10.json``; every model on five routes,
``paper_budget_5.json``; the dueling DQN-X of ``paper/dueling.json``, for our control claim), each
at the selected and at the last checkpoint; models are paired on the
same scenarios only. A piece of evidence *supports* a claim when rliable's probability that the claimed
model is better is significant at 95% (its stratified-bootstrap interval lies above 0.5),
*contradicts* it when the interval lies below 0.5, and is *inconclusive* otherwise. A claim is
"reproduced" when every piece supports it, "not reproduced" when none does and one contradicts it,
and "inconclusive" otherwise. The claims without a statistic across seeds (k = 3 converges fastest,
the heat maps, the attack figures' shapes) are judged by hand in docs/reproduction.md.

    python -m experiments.analysis [--results results]

Output: ``--results``/analysis.md, which ``python -m experiments.paper`` appends to table1.md.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from experiments.records import ResultsLayout, read_json

#: The paper's SafeDQN-X10 collision rate (Table 1), the target of issue 15.
PAPER_SAFEDQN_X10_COLLISIONS = 0.020
RATES = ("collision_rate", "conflict_rate", "success_rate", "max_step_rate")


@dataclass(frozen=True)
class Evidence:
    """One comparison in one study's data: ``better`` against ``worse`` on ``metric``."""

    source: str
    setting: str
    better: str
    worse: str
    metric: str
    better_value: float
    worse_value: float
    probability: float
    ci: tuple[float, float]
    seeds: int

    @property
    def verdict(self) -> str:
        if self.seeds < 2:
            return "one seed: not tested"
        if self.ci[0] > 0.5:
            return "supports"
        if self.ci[1] < 0.5:
            return "contradicts"
        return "inconclusive"


#: Each study's data: its file under the results folder, the budget it measured, and the name of each
#: model there (the threshold-rule study names the mean-rule runs "<model> mean"). Each file records its
#: scenario set, and only models met on the same set are compared.
SOURCES = (
    ("threshold_rules.json", "default budget (800k)", {"SafeDQN-X mean": "SafeDQN-X", "SafeDQN-10 mean": "SafeDQN-10"}),
    (os.path.join("paper", "paper_budget_x.json"), "paper budget (1.6M)", {}),
    (os.path.join("paper", "paper_budget_10.json"), "paper budget (1.6M)", {}),
    (os.path.join("paper", "paper_budget_5.json"), "paper budget (1.6M)", {}),
    (os.path.join("paper", "dueling.json"), "paper budget (1.6M)", {}),
)
#: The claims: (claim, the claimed better model, the other, the metric).
CLAIMS = (
    ("SafeDQN-X is safer than DQN-X (fewer collisions)", "SafeDQN-X", "DQN-X", "collision_rate"),
    ("SafeDQN-10 is safer than DQN-10 (fewer collisions)", "SafeDQN-10", "DQN-10", "collision_rate"),
    ("SafeDQN-5 is safer than DQN-5 (fewer collisions)", "SafeDQN-5", "DQN-5", "collision_rate"),
    ("SafeDQN-X has fewer conflicts than DQN-X", "SafeDQN-X", "DQN-X", "conflict_rate"),
    ("SafeDQN-10 has fewer conflicts than DQN-10", "SafeDQN-10", "DQN-10", "conflict_rate"),
    ("SafeDQN-5 has fewer conflicts than DQN-5", "SafeDQN-5", "DQN-5", "conflict_rate"),
    ("the local state beats the global one (DQN-X collides less than DQN-10)", "DQN-X", "DQN-10", "collision_rate"),
    ("the local state beats the global one (SafeDQN-X collides less than SafeDQN-10)", "SafeDQN-X", "SafeDQN-10",
     "collision_rate"),
    ("the local state beats the global one (DQN-X collides less than DQN-5)", "DQN-X", "DQN-5", "collision_rate"),
    ("the local state beats the global one (SafeDQN-X collides less than SafeDQN-5)", "SafeDQN-X", "SafeDQN-5",
     "collision_rate"),
    # Our control, not the paper's claim: the reference's DQN baseline has SafeDQN's dueling head.
    ("SafeDQN-X is safer than a DQN-X with the same dueling head (our control)", "SafeDQN-X", "DQN-X-dueling",
     "collision_rate"),
)  # fmt: skip


#: (budget, routes, (scenario base seed, count), checkpoint) -> model -> (source file, its comparison entry).
EntryIndex = dict[tuple[str, int, tuple[int, int], str], dict[str, tuple[str, dict[str, Any]]]]


def _entries(results: str) -> EntryIndex:
    """(budget, routes, scenario seeds, checkpoint) -> model -> (source file, its comparison entry), from every
    study's data present."""
    entries: EntryIndex = {}
    for source, budget, names in SOURCES:
        path = os.path.join(results, source)
        if not os.path.exists(path):
            continue
        data = read_json(path)
        scenarios = (data["scenarios"]["n_routes"], (data["scenarios"]["base_seed"], data["scenarios"]["n"]))
        for key, comparison in data["comparisons"].items():
            for model, entry in comparison["models"].items():
                if model in names or " " not in model:  # the other rules of the threshold study are not the paper's
                    # A model that several studies measured on the same scenarios keeps its first study's entry.
                    models = entries.setdefault((budget, *scenarios, key.split()[-1]), {})
                    models.setdefault(names.get(model, model), (source, entry))
    return entries


def _per_seed(entry: Mapping[str, Any]) -> dict[str, list[float]]:
    return {metric: list(entry["per_seed"][metric]) for metric in RATES}


def _pooled(entry: Mapping[str, Any], metric: str) -> float:
    pooled = entry.get("pooled")
    if pooled is not None:
        return float(pooled[metric])
    values = entry["per_seed"][metric]
    return float(sum(values) / len(values))


def _evidence(source: str, setting: str, entries: Mapping[str, Mapping[str, Any]], better: str, worse: str,
              metric: str, reps: int) -> Evidence:  # fmt: skip
    """rliable's probability that ``better`` improves on ``worse`` over the seeds of their two entries."""
    from sb3_safedqn.evaluation import cross_seed_statistics

    per_seed = {better: _per_seed(entries[better]), worse: _per_seed(entries[worse])}
    seeds = min(len(values[metric]) for values in per_seed.values())
    values = (_pooled(entries[better], metric), _pooled(entries[worse], metric))
    setting = f"{setting}, {seeds} seed{'s' if seeds != 1 else ''}"
    if seeds < 2:
        return Evidence(source, setting, better, worse, metric, *values, float("nan"), (float("nan"),) * 2, seeds)
    statistics = cross_seed_statistics(per_seed, [metric], comparisons=[(better, worse)], reps=reps)
    (item,) = [i for i in statistics.improvements if i.metric == metric]
    probability = (float(item.probability.value), (float(item.probability.low), float(item.probability.high)))
    return Evidence(source, setting, better, worse, metric, *values, *probability, seeds)


def collect(results: str, reps: int = 2000) -> dict[str, list[Evidence]]:
    """Every statistical claim's evidence in the studies' data under ``results``: each (budget, routes,
    checkpoint) where both of its models were measured on the same scenarios."""
    claims: dict[str, list[Evidence]] = {claim: [] for claim, _, _, _ in CLAIMS}
    for (budget, routes, _, checkpoint), models in _entries(results).items():
        for claim, better, worse, metric in CLAIMS:
            if better in models and worse in models:
                sources = " and ".join(dict.fromkeys(f"`{models[m][0]}`" for m in (better, worse)))
                entries = {better: models[better][1], worse: models[worse][1]}
                claims[claim].append(
                    _evidence(sources, f"{budget}, {routes} routes, {checkpoint} checkpoints", entries, better, worse,
                              metric, reps)
                )
    return claims


def mark(evidence: Sequence[Evidence]) -> str:
    """The claim's mark from its tested evidence (one-seed evidence is shown, not counted)."""
    verdicts = {e.verdict for e in evidence if e.seeds >= 2}
    if not verdicts:
        return "not measured"
    if verdicts == {"supports"}:
        return "reproduced"
    if "supports" not in verdicts and "contradicts" in verdicts:
        return "not reproduced"
    return "inconclusive"


def _rate(value: float) -> str:
    return f"{100 * value:.2f}%" if value < 0.01 else f"{100 * value:.1f}%"


def target_rows(results: str) -> list[str]:
    """SafeDQN-X10's pooled collision rate in each study against the paper's 2.0%."""
    rows = []
    for (budget, routes, _, checkpoint), models in _entries(results).items():
        if routes != 10 or "SafeDQN-X" not in models or not models["SafeDQN-X"][1].get("pooled"):
            continue
        source, entry = models["SafeDQN-X"]
        pooled, seeds = entry["pooled"], len(entry["per_seed"]["collision_rate"])
        ci = pooled["ci"]["collision_rate"]
        met = "met" if pooled["collision_rate"] <= PAPER_SAFEDQN_X10_COLLISIONS else "missed"
        rows.append(f"| {budget}, {checkpoint} checkpoints, {seeds} seed{'s' if seeds != 1 else ''} (`{source}`) | "
                    f"{_rate(pooled['collision_rate'])} [{_rate(ci[0])}, {_rate(ci[1])}] | {met} |")  # fmt: skip
    return rows


def write_analysis(results: str, reps: int = 2000) -> str:
    """Write ``results``/analysis.md and return its path."""
    claims = collect(results, reps)
    lines = [
        "## What reproduced, and what did not", "",
        "Generated by `python -m experiments.analysis` from the studies' data (rules in its docstring): a claim is "
        "*reproduced* when rliable's probability of improvement across seeds is significant at 95% in its favour on "
        "every piece of evidence, *not reproduced* when it is significant against it somewhere and nowhere for it, and "
        "*inconclusive* otherwise. Rates pool the episodes of every seed; P is the probability that the claimed model "
        "is better, with its stratified-bootstrap 95% interval. The claims without a cross-seed statistic are judged "
        "by hand in docs/reproduction.md, and each row of Table 1 above names its budget and seeds.", "",
        f"**SafeDQN-X10 collides in at most the paper's {_rate(PAPER_SAFEDQN_X10_COLLISIONS)}** (issue 15's target):", "",
        "| evidence | SafeDQN-X10 collisions [95% CI] | target |", "|---|---|---|", *target_rows(results), "",
        "| claim | mark | evidence: claimed model against the other, P [95% CI] |", "|---|---|---|",
    ]  # fmt: skip
    for claim, evidence in claims.items():
        cells = "<br>".join(
            f"{e.setting} ({e.source}): {_rate(e.better_value)} against {_rate(e.worse_value)} {e.metric.replace('_rate', '')}"
            + (f", P = {e.probability:.2f} [{e.ci[0]:.2f}, {e.ci[1]:.2f}]" if e.seeds >= 2 else "") + f" ({e.verdict})"
            for e in evidence
        )
        lines.append(f"| {claim} | **{mark(evidence)}** | {cells or 'no data'} |")
    path = ResultsLayout(results).output("analysis.md")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.analysis", description=__doc__.splitlines()[0])
    parser.add_argument("--results", default="results")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples of rliable's intervals")
    args = parser.parse_args(argv)
    with open(write_analysis(args.results, args.reps)) as f:
        print(f.read())


if __name__ == "__main__":
    main()
