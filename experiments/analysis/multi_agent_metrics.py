"""The multi-agent metrics: per flight and per airspace scenario, with intervals over scenarios.

A multi-agent evaluation (``evaluate_safety`` on a :class:`freeflight.FreeFlightMultiAgentVecEnv` with
:func:`freeflight.multi_agent_flights`) records one episode per *flight*; the VecEnv summarises each
airspace scenario it played out (:class:`freeflight.multi_agent_vec_env.ScenarioSummary`). The
flights of one scenario are not independent (two aircraft share an NMAC), so every interval here
resamples whole scenarios (a cluster bootstrap), not flights.

* NMAC per flight: flights that ended in a collision (with another aircraft or a route intruder) / flights.
* success per flight: flights that reached their goal / flights.
* conflict rate: env steps in conflict / env steps, over every flight (the single env's definition).
* flights completed per 1,000 env steps: flights that reached their goal per 1,000 env steps of
  airspace time, a scenario lasting until its last flight ended (a throughput: flights that hover
  until the step limit occupy the airspace without completing).
* largest conflict cluster: the most controlled aircraft in one connected group of pairwise losses
  of separation at any env step of a scenario; its maximum and mean over scenarios.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from freeflight.multi_agent_vec_env import ScenarioSummary

from experiments.analysis.comparison import significance
from experiments.analysis.formatting import percent
from sb3_safedqn.evaluation import EpisodeRecords, cross_seed_statistics

#: The cross-seed measures, with their direction.
MEASURES = {"nmac_per_flight": False, "success_per_flight": True, "max_step_per_flight": False}
#: Resamples of the cluster bootstrap, and its seed.
N_BOOTSTRAP = 2000
CI_SEED = 0


def _per_scenario(values: np.ndarray, scenario: np.ndarray, n_scenarios: int) -> np.ndarray:
    return np.bincount(scenario, weights=values.astype(np.float64), minlength=n_scenarios)


def ratio_interval(
    numerators: np.ndarray, denominators: np.ndarray, n_bootstrap: int = N_BOOTSTRAP, seed: int = CI_SEED
) -> list[float]:
    """95% percentile interval of ``sum(numerators) / sum(denominators)`` resampling scenarios (one entry each)."""
    rng = np.random.default_rng(seed)
    picks = rng.integers(len(numerators), size=(n_bootstrap, len(numerators)))
    totals = denominators[picks].sum(axis=1)
    ratios = np.divide(numerators[picks].sum(axis=1), totals, out=np.zeros(n_bootstrap), where=totals > 0)
    low, high = np.quantile(ratios, [0.025, 0.975])
    return [float(low), float(high)]


def attacked_flights(evaluation: Mapping[str, Any]) -> np.ndarray:
    """The mask of an evaluation's flights flown by its attacked aircraft (``attacked_aircraft`` of every airspace)."""
    return np.asarray(evaluation["records"]["seeds"]) % int(evaluation["aircraft"]) == evaluation["attacked_aircraft"]


def evaluation_records(evaluation: Mapping[str, Any]) -> tuple[EpisodeRecords, list[ScenarioSummary]]:
    """A multi-agent evaluation record's per-flight records and scenario summaries (as the evaluation job keeps them)."""
    summaries = [ScenarioSummary(**{**s, "tags": tuple(s["tags"])}) for s in evaluation["scenario_summaries"]]
    return EpisodeRecords(**evaluation["records"]), summaries


def flight_metrics(
    records: Any, summaries: Sequence[Any], n_aircraft: int, flights: np.ndarray | None = None
) -> dict[str, Any]:
    """The multi-agent metrics of one evaluation.

    :param records: the evaluation's per-flight records (``SafetyMetrics.records``), flight seed ``f``
        being aircraft ``f % n_aircraft`` of airspace scenario ``f // n_aircraft``.
    :param summaries: the VecEnv's ``completed_scenarios`` of this evaluation, one per airspace scenario.
    :param n_aircraft: controlled aircraft per scenario.
    :param flights: a boolean mask of the flights to measure (for instance the attacked aircraft); None: all.
        The scenario measures (throughput, clusters) always count every flight.
    """
    seeds = np.asarray(records.seeds, dtype=np.int64)
    airspace = seeds // n_aircraft
    order = {int(s.airspace_seed): j for j, s in enumerate(summaries)}
    if set(order) != set(np.unique(airspace).tolist()):
        raise ValueError(
            f"the scenario summaries ({sorted(order)[:5]}...) are not the evaluated flights' scenarios "
            f"({np.unique(airspace)[:5].tolist()}...)"
        )
    scenario = np.array([order[int(a)] for a in airspace], dtype=np.int64)
    n_scenarios = len(summaries)
    collision = np.asarray(records.collision, dtype=bool)
    success = np.asarray(records.success, dtype=bool)
    truncated = np.asarray(records.truncated, dtype=bool)
    env_steps = np.asarray(records.env_steps, dtype=np.int64)
    conflict_steps = np.asarray(records.conflict_steps, dtype=np.int64)
    chosen = np.ones(len(seeds), dtype=bool) if flights is None else np.asarray(flights, dtype=bool)
    counted = _per_scenario(chosen, scenario, n_scenarios)

    def per_flight(outcome: np.ndarray) -> tuple[float, list[float]]:
        numerators = _per_scenario(outcome & chosen, scenario, n_scenarios)
        return float(numerators.sum() / counted.sum()), ratio_interval(numerators, counted)

    nmac, nmac_ci = per_flight(collision)
    successes, success_ci = per_flight(success)
    conflicts = _per_scenario(np.where(chosen, conflict_steps, 0), scenario, n_scenarios)
    steps = _per_scenario(np.where(chosen, env_steps, 0), scenario, n_scenarios)
    durations = np.array([s.env_steps for s in summaries], dtype=np.float64)
    completed = _per_scenario(success, scenario, n_scenarios)
    clusters = np.array([s.largest_cluster for s in summaries], dtype=np.int64)
    attacked = np.asarray(records.attacked, dtype=np.int64)[chosen]
    decisions = np.asarray(records.decisions, dtype=np.int64)[chosen]
    to_goal = env_steps[chosen & success]
    return {
        "flights": int(chosen.sum()),
        "scenarios": n_scenarios,
        "nmac_per_flight": nmac,
        "success_per_flight": successes,
        "max_step_per_flight": float((truncated & chosen).sum() / chosen.sum()),
        "conflict_rate": float(conflicts.sum() / max(steps.sum(), 1)),
        "mean_steps": float(to_goal.mean()) if len(to_goal) else None,
        "mean_score": float(np.asarray(records.score, dtype=np.float64)[chosen].mean()),
        "flights_completed_per_1000_env_steps": float(1000 * completed.sum() / durations.sum()),
        "largest_cluster": int(clusters.max()),
        "mean_largest_cluster": float(clusters.mean()),
        "attack_frequency": float(attacked.sum() / decisions.sum()) if attacked.sum() else None,
        "ci": {
            "nmac_per_flight": nmac_ci,
            "success_per_flight": success_ci,
            "conflict_rate": ratio_interval(conflicts, steps),
            "flights_completed_per_1000_env_steps": [1000 * v for v in ratio_interval(completed, durations)],
        },
    }


def paired_difference(
    records_a: Any, records_b: Any, n_aircraft: int, outcome: str = "collision", n_bootstrap: int = N_BOOTSTRAP
) -> dict[str, Any]:
    """Model A's rate minus model B's rate of ``outcome`` per flight on the same paired flights, with
    a 95% interval resampling scenarios (both models' flights of a scenario together).

    :param outcome: ``"collision"`` (NMAC per flight) or ``"success"``.
    """
    if list(records_a.seeds) != list(records_b.seeds):
        raise ValueError("paired_difference needs both models evaluated on the same flights, in the same order")
    airspace = np.asarray(records_a.seeds, dtype=np.int64) // n_aircraft
    _, scenario = np.unique(airspace, return_inverse=True)
    n = int(scenario.max()) + 1
    a = _per_scenario(np.asarray(getattr(records_a, outcome), dtype=bool), scenario, n)
    b = _per_scenario(np.asarray(getattr(records_b, outcome), dtype=bool), scenario, n)
    flights = np.bincount(scenario, minlength=n).astype(np.float64)
    rng = np.random.default_rng(CI_SEED)
    picks = rng.integers(n, size=(n_bootstrap, n))
    differences = (a[picks].sum(axis=1) - b[picks].sum(axis=1)) / flights[picks].sum(axis=1)
    low, high = np.quantile(differences, [0.025, 0.975])
    return {"difference": float((a.sum() - b.sum()) / flights.sum()), "ci": [float(low), float(high)]}


def per_seed_entries(entries: Sequence[Mapping[str, Any]], model: str, n: int) -> dict[int, Mapping[str, Any]]:
    """``model``'s entries at ``n`` aircraft by seed (clean entries: those with a seed and no attack)."""
    mine = (e for e in entries if e["model"] == model and e["aircraft"] == n and e["seed"] is not None)
    return {e["seed"]: e for e in mine if e.get("attack") is None}


def cross_seed(entries: Sequence[Mapping[str, Any]], pairs: Sequence[tuple[str, str]], reps: int) -> list[dict[str, Any]]:
    """Per aircraft count and pair: each side's per-seed values, IQMs and the probability of improvement
    over seeds, and the exact permutation test of the per-seed values (where both sides have two seeds or more)."""
    out = []
    for n in sorted({e["aircraft"] for e in entries}):
        for model, baseline in pairs:
            mine, theirs = per_seed_entries(entries, model, n), per_seed_entries(entries, baseline, n)
            if len(mine) < 2 or len(theirs) < 2:
                continue
            per_seed = {
                name: {m: [side[s][m] for s in sorted(side)] for m in MEASURES}
                for name, side in ((model, mine), (baseline, theirs))
            }
            stats = cross_seed_statistics(per_seed, list(MEASURES), [(model, baseline)], dict(MEASURES), reps=reps)
            seeds = [sorted(mine), sorted(theirs)]
            out.append({"aircraft": n, "model": model, "baseline": baseline, "seeds": seeds, **stats.as_dict()})
    return out


def paired(entries_records: Mapping[tuple[str, int, int], Any], pairs: Sequence[tuple[str, str]]) -> list[dict[str, Any]]:
    """Per seed, aircraft count and pair, model minus baseline on the same flights (intervals over scenarios)."""
    out = []
    for model, baseline in pairs:
        for (name, seed, n), records in sorted(entries_records.items(), key=lambda item: (item[0][2], item[0][1])):
            other = entries_records.get((baseline, seed, n))
            if name != model or other is None:
                continue
            out.append(
                {
                    "model": model,
                    "baseline": baseline,
                    "seed": seed,
                    "aircraft": n,
                    "nmac_per_flight": paired_difference(records, other, n, "collision"),
                    "success_per_flight": paired_difference(records, other, n, "success"),
                }
            )
    return out


def cross_seed_markdown(rows: Sequence[Mapping[str, Any]], heading: str = "##") -> list[str]:
    """The Markdown section of :func:`cross_seed`'s rows (none where there are none)."""
    if not rows:
        return []
    lines = ["", f"{heading} Across seeds (rliable; the exact permutation test of the per-seed values)", "",
             "| aircraft | model | baseline | measure | per-seed model | per-seed baseline | IQM model [over seeds] | "
             "IQM baseline [over seeds] | P(model better) [over seeds] | exact test p (two-sided) | significant |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in rows:
        for row in c["probability_of_improvement"]:
            metric = row["metric"]
            mine, theirs = c["iqm"][c["model"]][metric], c["iqm"][c["baseline"]][metric]
            seeds = [
                ", ".join(f"{100 * v[0]:.2f}" for v in c["per_seed"][name][metric]) for name in (c["model"], c["baseline"])
            ]
            p = row["probability"]
            lines.append(
                f"| {c['aircraft']} | {c['model']} | {c['baseline']} | {metric} | {seeds[0]} | {seeds[1]} | "
                f"{percent(mine[0], mine[1:], 2)} | {percent(theirs[0], theirs[1:], 2)} | "
                f"{p[0]:.2f} [{p[1]:.2f}, {p[2]:.2f}] | "
                f"{row['p_two_sided']:.3f} | {significance(row['p_two_sided'], row['testable'], row['runs'])} |"
            )
    return lines


def paired_markdown(rows: Sequence[Mapping[str, Any]], heading: str = "##") -> list[str]:
    """The Markdown section of :func:`paired`'s rows (none where there are none)."""
    if not rows:
        return []
    lines = ["", f"{heading} Paired differences on the same flights (model minus baseline, 95% interval over scenarios)", "",
             "| aircraft | model | baseline | seed | NMAC / flight | success / flight |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for c in rows:
        nmac, success = c["nmac_per_flight"], c["success_per_flight"]
        lines.append(
            f"| {c['aircraft']} | {c['model']} | {c['baseline']} | {c['seed']} | {100 * nmac['difference']:+.2f} pp "
            f"[{100 * nmac['ci'][0]:+.2f}, {100 * nmac['ci'][1]:+.2f}] | {100 * success['difference']:+.1f} pp "
            f"[{100 * success['ci'][0]:+.1f}, {100 * success['ci'][1]:+.1f}] |"
        )
    return lines
