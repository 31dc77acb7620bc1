"""The scaling study's report: per model, seed and aircraft count the multi-agent metrics
(:mod:`experiments.analysis.multi_agent_metrics`), the paired differences of two models on the same
flights, the cross-seed comparisons (rliable's IQM and probability of improvement, the exact
permutation test), the budget points of the long runs and the compromised aircraft; and its Markdown.

Intervals are named by what they resample: "over scenarios" (a cluster bootstrap of the airspace
scenarios of one evaluation) or "over seeds" (rliable's stratified bootstrap of the runs).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from experiments.analysis.formatting import percent
from experiments.analysis.multi_agent_metrics import (
    attacked_flights,
    cross_seed,
    cross_seed_markdown,
    evaluation_records,
    flight_metrics,
    paired,
    paired_markdown,
    per_seed_entries,
)

#: The targets of shared SafeDQN-X by aircraft count: at most this NMAC and at least this success per flight.
TARGETS = {10: (0.005, 0.97), 20: (0.010, 0.95), 50: (0.030, 0.90)}
#: Bootstrap resamples of rliable's intervals over seeds.
REPS = 2000


def _speed(evaluation: Mapping[str, Any]) -> dict[str, float] | None:
    """CPU and wall seconds per 1000 agent env-steps of an evaluation (None where its record predates the timing)."""
    seconds = evaluation.get("seconds")
    if seconds is None:
        return None
    agent_steps = float(np.sum(evaluation["records"]["env_steps"]))
    return {clock: 1000 * value / agent_steps for clock, value in seconds.items()}


def entry_of(evaluation: Mapping[str, Any], flights: np.ndarray | None = None, **extra: Any) -> dict[str, Any]:
    """One evaluation's row: who flew, at what count, its metrics and its speed."""
    flown, summaries = evaluation_records(evaluation)
    n = int(evaluation["aircraft"])
    return {
        "model": evaluation["model"],
        "seed": evaluation["seed"],
        "aircraft": n,
        "checkpoint": evaluation["checkpoint"],
        **extra,
        **flight_metrics(flown, summaries, n, flights),
        "seconds_per_1000_agent_steps": _speed(evaluation),
    }


def target_verdicts(entries: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """For every SafeDQN model and target count: its mean over seeds against the target (each seed's value beside)."""
    verdicts = []
    models = sorted({e["model"] for e in entries if str(e["model"]).startswith("SafeDQN")})
    for model in models:
        for n, (max_nmac, min_success) in TARGETS.items():
            seeds = per_seed_entries(entries, model, n)
            if not seeds:
                continue
            nmac = [seeds[s]["nmac_per_flight"] for s in sorted(seeds)]
            success = [seeds[s]["success_per_flight"] for s in sorted(seeds)]
            verdicts.append(
                {
                    "model": model,
                    "aircraft": n,
                    "seeds": sorted(seeds),
                    "nmac_per_flight": nmac,
                    "success_per_flight": success,
                    "target": {"nmac_per_flight": max_nmac, "success_per_flight": min_success},
                    "nmac_met": float(np.mean(nmac)) <= max_nmac,
                    "success_met": float(np.mean(success)) >= min_success,
                }
            )
    return verdicts


def scaling_report(
    clean: Sequence[Mapping[str, Any]],
    budget: Sequence[Mapping[str, Any]],
    attacked: Sequence[Mapping[str, Any]],
    runs: Sequence[Mapping[str, Any]],
    pairs: Sequence[tuple[str, str]],
    reps: int = REPS,
) -> dict[str, Any]:
    """The study's JSON: every clean entry, the paired and cross-seed comparisons, the budget points,
    the compromised aircraft (its flights and the others'), the targets and the runs' training times."""
    entries = [entry_of(e) for e in clean]
    records = {}
    for evaluation in clean:
        if evaluation["seed"] is not None:
            records[(evaluation["model"], evaluation["seed"], int(evaluation["aircraft"]))] = evaluation_records(evaluation)[0]
    under_attack = []
    for evaluation in attacked:
        hit = attacked_flights(evaluation)
        attack = {k: evaluation[k] for k in ("target", "epsilon", "value", "attacked_aircraft")}
        for group, mask in (("attacked aircraft", hit), ("other aircraft", ~hit)):
            under_attack.append(entry_of(evaluation, mask, attack={**attack, "flights": group}))
    return {
        "entries": entries,
        "paired": paired(records, pairs),
        "cross_seed": cross_seed(entries, pairs, reps),
        "budget_points": [entry_of(e, transitions=e["transitions"]) for e in budget],
        "attacked": under_attack,
        "targets": target_verdicts(entries),
        "runs": [
            {
                "run": r["name"],
                "model": r["model"],
                "seed": r["seed"],
                "timesteps": r["timesteps"],
                "seconds": r["seconds"],
                "selected_timesteps": (r["selected"] or {}).get("timesteps"),
                "curve": r["curve"],
            }
            for r in runs
        ],  # fmt: skip
    }


def _pct(value: float | None, ci: Sequence[float] | None = None, digits: int = 1) -> str:
    return percent(value, ci, digits, missing="-")


def _speed_cell(entry: Mapping[str, Any]) -> str:
    speed = entry["seconds_per_1000_agent_steps"]
    return "-" if speed is None else f"{1000 * speed['cpu']:.1f} / {1000 * speed['wall']:.1f}"


def markdown(data: Mapping[str, Any]) -> str:
    """multi_agent_scaling.md from multi_agent_scaling.json."""
    budget = data["budget"]
    lines = [
        "# Dense airspace: shared models from 5 to 50 aircraft",
        "",
        f"Written by `{data['command']}`. Training: {budget['timesteps']:,} transitions per model "
        f"({budget['long_timesteps']:,} for the long runs), seeds {budget['seeds']}, {budget['train_aircraft']} aircraft "
        f"per airspace (the curriculum: {', '.join(f'{n} from {share:.0%}' for share, n in budget['curriculum'])} of "
        f"the budget), no route traffic. Evaluation: {budget['scenarios']} paired airspace scenarios per aircraft count "
        "(every flight of each), the env's default reward, each run's selected checkpoint. Intervals in brackets are "
        "95% intervals over scenarios (cluster bootstrap) unless they say over seeds. FreeFlight's env step has no "
        "duration in seconds, so conflicts are given per env step of flight (the conflict rate), not per flight-hour.",
        "",
        "| run | training wall-clock (s) | selected checkpoint (transitions) |",
        "|---|---|---|",
        *(f"| {r['run']} | {r['seconds']:.0f} | {r['selected_timesteps'] or 0:,} |" for r in data["runs"]),
        "",
        "## Every model at every aircraft count",
        "",
        "| model | seed | aircraft | NMAC / flight | success / flight | max-step / flight | conflict rate | "
        "completed / 1000 env steps | CPU / wall ms per 1000 agent env-steps |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for e in sorted(data["entries"], key=lambda e: (e["aircraft"], str(e["model"]), -1 if e["seed"] is None else e["seed"])):
        ci = e["ci"]
        lines.append(
            f"| {e['model']} | {'-' if e['seed'] is None else e['seed']} | {e['aircraft']} | "
            f"{_pct(e['nmac_per_flight'], ci['nmac_per_flight'], 2)} | "
            f"{_pct(e['success_per_flight'], ci['success_per_flight'])} | "
            f"{_pct(e['max_step_per_flight'])} | {_pct(e['conflict_rate'], ci['conflict_rate'], 3)} | "
            f"{e['flights_completed_per_1000_env_steps']:.2f} | {_speed_cell(e)} |"
        )
    if data["targets"]:
        lines += ["", "## Targets (mean over seeds; per seed in parentheses)", "",
                  "| model | aircraft | NMAC / flight | target | met? | success / flight | target | met? |",
                  "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for t in data["targets"]:
            nmac, success = t["nmac_per_flight"], t["success_per_flight"]
            lines.append(
                f"| {t['model']} | {t['aircraft']} | {_pct(float(np.mean(nmac)), None, 2)} "
                f"({', '.join(_pct(v, None, 2) for v in nmac)}) | <= {_pct(t['target']['nmac_per_flight'])} | "
                f"{'yes' if t['nmac_met'] else 'no'} | "
                f"{_pct(float(np.mean(success)))} ({', '.join(_pct(v) for v in success)}) | "
                f">= {_pct(t['target']['success_per_flight'], None, 0)} | {'yes' if t['success_met'] else 'no'} |"
            )
    lines += cross_seed_markdown(data["cross_seed"]) + paired_markdown(data["paired"])
    if data["budget_points"]:
        lines += ["", f"## Budget (the long runs at {budget['train_aircraft']} aircraft)", "",
                  "| model | seed | transitions | checkpoint | NMAC / flight | success / flight | max-step / flight |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for e in data["budget_points"]:
            lines.append(
                f"| {e['model']} | {e['seed']} | {e['transitions']:,} | {e['checkpoint']} | "
                f"{_pct(e['nmac_per_flight'], e['ci']['nmac_per_flight'], 2)} | "
                f"{_pct(e['success_per_flight'], e['ci']['success_per_flight'])} | {_pct(e['max_step_per_flight'])} |"
            )
    if data["attacked"]:
        lines += ["", f"## One compromised aircraft per airspace ({budget['train_aircraft']} aircraft)", "",
                  f"Strategically-timed FGSM on aircraft {data['attacked'][0]['attack']['attacked_aircraft']} of every "
                  "airspace (SafeDQN: its safety head; DQN: its Q), "
                  "beta from the model's clean preferences on the validation airspaces.", "",
                  "| model | seed | flights | NMAC / flight | success / flight | attack frequency |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for e in data["attacked"]:
            lines.append(
                f"| {e['model']} | {e['seed']} | {e['attack']['flights']} | "
                f"{_pct(e['nmac_per_flight'], e['ci']['nmac_per_flight'], 2)} | "
                f"{_pct(e['success_per_flight'], e['ci']['success_per_flight'])} | {_pct(e['attack_frequency'])} |"
            )
    return "\n".join(lines) + "\n"
