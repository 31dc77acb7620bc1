"""Table 1: its rows from evaluation records, pooled over seeds, the paper's values, and the table in Markdown."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from freeflight import FreeFlightEnv

from experiments.analysis.formatting import percent
from sb3_safedqn.evaluation import EpisodeRecords, interquartile_mean, summarize

#: The paper's Table 1 (500 scenarios each): (model, routes) -> collision %, conflict %, max-step %, avg steps, score.
PAPER_TABLE = {
    ("DQN", 5): (5.2, 1.69, 0.6, 207, 0.43),
    ("SafeDQN", 5): (3.0, 0.56, 2.8, 316, 0.65),
    ("DQN-X", 5): (7.0, 1.98, 0.2, 214, 0.32),
    ("SafeDQN-X", 5): (0.6, 0.29, 2.6, 321, 0.82),
    ("DQN", 10): (15.0, 5.52, 0.0, 203, -0.63),
    ("SafeDQN", 10): (11.8, 1.71, 3.8, 325, -0.02),
    ("DQN-X", 10): (11.8, 3.69, 0.0, 217, -0.23),
    ("SafeDQN-X", 10): (2.0, 1.02, 1.8, 316, 0.50),
}
IQM_METRICS = ("collision_rate", "conflict_rate", "max_step_rate", "success_rate", "mean_score")


def conflict_penalty_of(env_kwargs: dict[str, Any]) -> float:
    """The conflict penalty per env step of a FreeFlight env built with ``env_kwargs`` (the env's default if unset)."""
    return FreeFlightEnv(**env_kwargs).conflict_penalty


def rescored(
    score: Sequence[float] | np.ndarray,
    conflict_steps: Sequence[float | None] | np.ndarray,
    collision: Sequence[bool | None] | np.ndarray,
    penalty: float,
    measured: float,
) -> np.ndarray:
    """Episode scores as they would be with another conflict penalty per env step.

    The env penalises every env step in conflict by its conflict penalty, except a collision step,
    which counts as a conflict step but takes the collision penalty instead (freeflight.FreeFlightEnv,
    "Rewards"). So an episode with ``c`` conflict steps and a collision took ``c - 1`` conflict penalties.

    :param score: episode scores measured with the conflict penalty ``measured``.
    :param conflict_steps: env steps in conflict per episode.
    :param collision: whether each episode ended in a collision.
    :param penalty: the conflict penalty to rescore with.
    :param measured: the conflict penalty the scores were measured with.
    """
    penalised = np.asarray(conflict_steps, float) - np.asarray(collision, float)
    return np.asarray(score, float) + (penalty - measured) * penalised


def pooled_row(
    model: str, routes: int, evaluations: Sequence[dict[str, Any]], budget: str, training_conflict_penalty: float
) -> dict[str, Any]:
    """One Table 1 row: episodes pooled over seeds (bootstrap CIs over all of them) plus the IQM over seeds.

    :param model: the row's model ("SafeDQN-X").
    :param routes: the row's route count.
    :param evaluations: the evaluation records of every seed, with per-episode ``records``.
    :param budget: the budget's name.
    :param training_conflict_penalty: the conflict penalty the models trained with; ``avg_score_paper_scale``
        is the score at that scale (the paper's: see hyperparams/safedqn.yml).
    """
    if not evaluations:
        raise ValueError(f"no evaluations for the Table 1 row {model}, {routes} routes")
    pooled = EpisodeRecords()
    for evaluation in evaluations:
        for key, values in evaluation["records"].items():
            getattr(pooled, key).extend(values)
    metrics = summarize(pooled)
    measured = conflict_penalty_of(evaluations[0]["spec"]["env_kwargs"])
    paper_scale = rescored(pooled.score, pooled.conflict_steps, pooled.collision, training_conflict_penalty, measured)
    per_seed = [e["metrics"] for e in evaluations]
    return {
        "model": model,
        "routes": routes,
        "seeds": [e["seed"] for e in evaluations],
        "episodes": metrics.episodes,
        "budget": budget,
        "checkpoint": evaluations[0].get("checkpoint", "selected"),
        "collision_rate": metrics.collision_rate,
        "conflict_rate": metrics.conflict_rate,
        "max_step_rate": metrics.max_step_rate,
        "avg_steps": metrics.mean_steps,
        "avg_score": metrics.mean_score,
        "avg_score_paper_scale": float(np.mean(paper_scale)),
        "success_rate": metrics.success_rate,
        "ci": {k: list(v) for k, v in metrics.ci.items()},
        "iqm_over_seeds": {name: interquartile_mean([m[name] for m in per_seed]) for name in IQM_METRICS},
        "per_seed": per_seed,
    }


def table_markdown(
    rows: Sequence[dict[str, Any]], header: Sequence[str], analysis: str | None = None, source: str = "results/table1.json"
) -> str:
    """Table 1 in Markdown, ours beside the paper's, under ``header`` lines, with ``analysis`` appended.

    :param source: the JSON file the rows are kept in (named for the per-seed values).
    """
    lines = [
        "# Table 1: ours beside the paper's",
        "",
        *header,
        "",
        "| Model | Budget | Collision (ours) | paper | Conflict (ours) | paper | Max-step (ours) | paper | Avg steps (ours) "
        "| paper | Score (ours) | score* | paper | Success (ours) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        paper = PAPER_TABLE.get((row["model"], row["routes"]))
        label = f"{row['model']}{'' if row['model'].endswith('X') else '-'}{row['routes']}"
        ours = [
            percent(row["collision_rate"], row["ci"]["collision_rate"]),
            percent(row["conflict_rate"], digits=2),
            percent(row["max_step_rate"]),
            f"{row['avg_steps']:.0f}",
        ]
        theirs = ["-"] * 5 if paper is None else [f"{paper[0]:.1f}%", f"{paper[1]:.2f}%", f"{paper[2]:.1f}%", f"{paper[3]}"]
        cells = [label, f"{row['budget']}, {len(row['seeds'])} seed{'s' if len(row['seeds']) != 1 else ''}"]
        for mine, paper_value in zip(ours, theirs, strict=False):
            cells += [mine, paper_value]
        cells += [
            f"{row['avg_score']:.2f}",
            f"{row['avg_score_paper_scale']:.2f}",
            "-" if paper is None else f"{paper[4]:.2f}",
            percent(row["success_rate"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"Per-seed interquartile means and per-seed values are in {source}.", ""]
    if analysis:
        lines.append(analysis)
    return "\n".join(lines) + "\n"
