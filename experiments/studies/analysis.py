"""The claims: results/analysis.md, regenerated from the studies' data, every statistical claim of the
paper marked from the numbers across seeds.

Each claim is tested on every piece of evidence that has it: the threshold-rule study's mean-rule
runs (default budget, 3 seeds, 1000 ten-route scenarios; ``threshold_rules.json``) and the paper
budget's comparisons (3 seeds, 1000 scenarios: the X models and the 10-route ones on ten routes,
``paper/paper_budget_x.json`` and ``paper_budget_10.json``; every model on five routes,
``paper_budget_5.json``; the dueling DQN-X of ``paper/dueling.json``, for our control claim, and the
safety-head study's five seeds of SafeDQN-X with both rules, DQN-X-dueling and DQN-X,
``paper/safety_head.json``, which take precedence over the same models' older entries), each
at the selected and at the last checkpoint; models are paired on the
same scenarios only. The multi-agent claims read the multi-agent study's own cross-seed comparisons
of NMAC per flight (``multi_agent.json``, one piece per aircraft count; the values shown are the means
of the per-seed rates). Each claim is stated in advance in one direction, so each piece of evidence is
tested one-sided, by the exact permutation test of the per-seed values (every split of the seeds):
it *supports* the claim when that test's p-value of "the claimed model is better" is below 5%,
*contradicts* it when the p-value of the other direction is, and is *inconclusive* otherwise; it is
*not testable* when its seed counts cannot reach 5% at all (3 seeds against 3: the smallest p is
1/20). rliable's probability of improvement and its stratified-bootstrap interval are shown beside
it, but decide nothing: with complete separation of a few seeds the interval collapses to
[1.00, 1.00]. A claim is "reproduced" when every tested piece supports it, "not reproduced" when
none does and one contradicts it, "not testable" when no piece could be tested, and "inconclusive"
otherwise. The claims without a statistic across seeds (k = 3 converges fastest,
the heat maps, the attack figures' shapes) are judged by hand in docs/reproduction.md.

    python -m experiments analysis [--results results]

Output: ``--results``/analysis.md, which the paper study's table stage appends to table1.md.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from experiments.analysis.formatting import small_percent
from experiments.jobs.records import read_json
from experiments.studies.common import (
    add_reps_argument,
)
from experiments.studies.study import Study
from experiments.studies.threshold_rules import MEAN_RULE, model_label
from sb3_safedqn.evaluation import ALPHA, cross_seed_statistics

#: The paper's SafeDQN-X10 collision rate (Table 1), the target this reproduction set itself.
PAPER_SAFEDQN_X10_COLLISIONS = 0.020
RATES = ("collision_rate", "conflict_rate", "success_rate", "max_step_rate")


@dataclass(frozen=True)
class ClaimEvidence:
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
    #: The exact permutation test's one-sided p-values (claimed model better; the other better) and the
    #: smallest p-value its seed counts allow.
    p_better: float = float("nan")
    p_worse: float = float("nan")
    smallest_p: float = float("nan")

    @property
    def verdict(self) -> str:
        if self.seeds < 2:
            return "one seed: not tested"
        if not self.smallest_p < ALPHA:
            return "not testable at 5%"
        if self.p_better < ALPHA:
            return "supports"
        if self.p_worse < ALPHA:
            return "contradicts"
        return "inconclusive"


#: Each study's data: its file under the results folder, the budget it measured, and the name of each
#: model there (the threshold-rule study names the mean-rule runs "<model> mean"). Each file records its
#: scenario set, and only models met on the same set are compared.
SOURCES: tuple[tuple[str, str, dict[str, str]], ...] = (
    ("threshold_rules.json", "default budget (800k)", {model_label(m, MEAN_RULE): m for m in ("SafeDQN-X", "SafeDQN-10")}),
    # The safety-head study first: its five seeds of SafeDQN-X, DQN-X and DQN-X-dueling, where the older
    # comparisons hold three of the same runs.
    (os.path.join("paper", "safety_head.json"), "paper budget (1.6M)", {}),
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
    (
        "the local state beats the global one (SafeDQN-X collides less than SafeDQN-10)",
        "SafeDQN-X",
        "SafeDQN-10",
        "collision_rate",
    ),
    ("the local state beats the global one (DQN-X collides less than DQN-5)", "DQN-X", "DQN-5", "collision_rate"),
    (
        "the local state beats the global one (SafeDQN-X collides less than SafeDQN-5)",
        "SafeDQN-X",
        "SafeDQN-5",
        "collision_rate",
    ),
    # Our control, not the paper's claim: the reference's DQN baseline has SafeDQN's dueling head.
    (
        "SafeDQN-X is safer than a DQN-X with the same dueling head (our control)",
        "SafeDQN-X",
        "DQN-X-dueling",
        "collision_rate",
    ),
    (
        "SafeDQN-X with the library's default rule is safer than a DQN-X with the same dueling head (our control)",
        "SafeDQN-X-meanmargin5pct",
        "DQN-X-dueling",
        "collision_rate",
    ),
)


#: The multi-agent study's claims, tested on its data (``multi_agent.json``: its cross-seed comparisons of
#: NMAC per flight at each aircraft count, which it computes with the same statistics).
MULTI_AGENT_SOURCE = "multi_agent.json"
MULTI_AGENT_CLAIMS = (
    ("in multi-agent airspace, shared SafeDQN-X has fewer NMAC per flight than shared DQN-X", "SafeDQN-X", "DQN-X"),
    (
        "in multi-agent airspace, shared SafeDQN-X has fewer NMAC per flight than a shared DQN-X with the same "
        "dueling head (our control)",
        "SafeDQN-X",
        "DQN-X-dueling",
    ),
)


def multi_agent_evidence(results: str) -> dict[str, list[ClaimEvidence]]:
    """Each multi-agent claim's evidence: the multi-agent study's cross-seed comparison at every aircraft count."""
    claims: dict[str, list[ClaimEvidence]] = {claim: [] for claim, _, _ in MULTI_AGENT_CLAIMS}
    path = os.path.join(results, MULTI_AGENT_SOURCE)
    if not os.path.exists(path):
        return claims
    data = read_json(path)
    timesteps = data["budget"]["timesteps"]
    for claim, better, worse in MULTI_AGENT_CLAIMS:
        for c in data.get("cross_seed", []):
            if (c["model"], c["baseline"]) != (better, worse):
                continue
            (row,) = [r for r in c["probability_of_improvement"] if r["metric"] == "nmac_per_flight"]
            runs = row["runs"]
            values = [float(np.mean(c["per_seed"][name]["nmac_per_flight"])) for name in (better, worse)]
            probability = row["probability"]
            claims[claim].append(
                ClaimEvidence(
                    source=f"`{MULTI_AGENT_SOURCE}`",
                    setting=f"{timesteps:,} transitions, {c['aircraft']} aircraft, selected checkpoints, {min(runs)} seeds",
                    better=better,
                    worse=worse,
                    metric="nmac_per_flight",
                    better_value=values[0],
                    worse_value=values[1],
                    probability=probability[0],
                    ci=(probability[1], probability[2]),
                    seeds=min(runs),
                    p_better=row["p_better"],
                    p_worse=row["p_worse"],
                    smallest_p=1 / math.comb(runs[0] + runs[1], runs[0]),
                )
            )
    return claims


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


def _evidence(
    source: str, setting: str, entries: Mapping[str, Mapping[str, Any]], better: str, worse: str, metric: str, reps: int
) -> ClaimEvidence:
    """rliable's probability that ``better`` improves on ``worse`` over the seeds of their two entries."""
    per_seed = {better: _per_seed(entries[better]), worse: _per_seed(entries[worse])}
    seeds = min(len(values[metric]) for values in per_seed.values())
    values = (_pooled(entries[better], metric), _pooled(entries[worse], metric))
    setting = f"{setting}, {seeds} seed{'s' if seeds != 1 else ''}"
    if seeds < 2:
        return ClaimEvidence(source, setting, better, worse, metric, *values, float("nan"), (float("nan"),) * 2, seeds)
    statistics = cross_seed_statistics(per_seed, [metric], comparisons=[(better, worse)], reps=reps)
    (item,) = [i for i in statistics.improvements if i.metric == metric]
    probability = (float(item.probability.value), (float(item.probability.low), float(item.probability.high)))
    test = item.test  # the exact permutation test cross_seed_statistics ran with the probability of improvement
    return ClaimEvidence(
        source, setting, better, worse, metric, *values, *probability, seeds, test.p_better, test.p_worse, test.smallest_p
    )


def collect(results: str, reps: int = 2000) -> dict[str, list[ClaimEvidence]]:
    """Every statistical claim's evidence in the studies' data under ``results``: each (budget, routes,
    checkpoint) where both of its models were measured on the same scenarios."""
    claims: dict[str, list[ClaimEvidence]] = {claim: [] for claim, _, _, _ in CLAIMS}
    for (budget, routes, _, checkpoint), models in _entries(results).items():
        for claim, better, worse, metric in CLAIMS:
            if better in models and worse in models:
                sources = " and ".join(dict.fromkeys(f"`{models[m][0]}`" for m in (better, worse)))
                entries = {better: models[better][1], worse: models[worse][1]}
                claims[claim].append(
                    _evidence(
                        sources, f"{budget}, {routes} routes, {checkpoint} checkpoints", entries, better, worse, metric, reps
                    )
                )
    return claims


def mark(evidence: Sequence[ClaimEvidence]) -> str:
    """The claim's mark from its tested evidence (one-seed evidence is shown, not counted)."""
    measured = {e.verdict for e in evidence if e.seeds >= 2}
    verdicts = measured - {"not testable at 5%"}
    if not verdicts:
        return "not testable" if measured else "not measured"
    if verdicts == {"supports"}:
        return "reproduced"
    if "supports" not in verdicts and "contradicts" in verdicts:
        return "not reproduced"
    return "inconclusive"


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
        rows.append(
            f"| {budget}, {checkpoint} checkpoints, {seeds} seed{'s' if seeds != 1 else ''} (`{source}`) | "
            f"{small_percent(pooled['collision_rate'])} [{small_percent(ci[0])}, {small_percent(ci[1])}] | {met} |"
        )
    return rows


def analysis_markdown(results: str, reps: int = 2000) -> str:
    """analysis.md from the studies' data under ``results``."""
    claims = {**collect(results, reps), **multi_agent_evidence(results)}
    lines = [
        "## What reproduced, and what did not",
        "",
        "Generated by `python -m experiments.analysis` from the studies' data (rules in its docstring). Each piece of "
        "evidence is tested one-sided, in the claim's direction, by the exact permutation test of the per-seed values: "
        "it *supports* the claim at p < 0.05, *contradicts* it at p < 0.05 the other way, and is *not testable* where "
        "its seed counts cannot reach 0.05 (3 seeds against 3: the smallest p is 0.05). A claim is *reproduced* when "
        "every tested piece supports it, *not reproduced* when none does and one contradicts it, *not testable* when "
        "no piece could be tested, and *inconclusive* otherwise. Rates pool the episodes of every seed; P is rliable's "
        "probability that the claimed model is better, with its stratified-bootstrap 95% interval over seeds, shown "
        "but not deciding (it collapses to [1.00, 1.00] whenever a few seeds separate). The claims without a "
        "cross-seed statistic are judged by hand in docs/reproduction.md, and each row of Table 1 above names its "
        "budget and seeds.",
        "",
        # The target's line, as the results committed with the study write it.
        f"**SafeDQN-X10 collides in at most the paper's {small_percent(PAPER_SAFEDQN_X10_COLLISIONS)}** (our target):",
        "",
        "| evidence | SafeDQN-X10 collisions [95% CI over episodes] | target |",
        "|---|---|---|",
        *target_rows(results),
        "",
        "| claim | mark | evidence: claimed model against the other, P [95% CI over seeds], exact one-sided p |",
        "|---|---|---|",
    ]
    for claim, evidence in claims.items():
        cells = "<br>".join(
            f"{e.setting} ({e.source}): {small_percent(e.better_value)} against {small_percent(e.worse_value)} "
            f"{e.metric.replace('_rate', '').replace('_per_flight', ' per flight')}"
            + (f", P = {e.probability:.2f} [{e.ci[0]:.2f}, {e.ci[1]:.2f}], p = {e.p_better:.3g}" if e.seeds >= 2 else "")
            + f" ({e.verdict})"
            for e in evidence
        )
        lines.append(f"| {claim} | **{mark(evidence)}** | {cells or 'no data'} |")
    return "\n".join(lines) + "\n"


class AnalysisStudy(Study):
    __doc__ = __doc__
    name = "analysis"
    stages = ("table",)
    jobs = False

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        add_reps_argument(parser)

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {"analysis.md": analysis_markdown(results, args.reps)}


STUDY = AnalysisStudy()
