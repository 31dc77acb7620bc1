"""Why do our agents fly longer than the paper's? Env steps to the goal, taken apart (issue 15.7).

The env steps of a successful episode are its path length divided by its mean speed, so a long
episode is either a long path (detours, loops) or a slow one. For every selected checkpoint of the
paper study's X models in each ``--results`` folder, and for the heuristic pilot, this flies the
same paired ten-route scenarios and measures, over the successful episodes:

* ``steps``: env steps to the goal (the number Table 1 reports);
* ``path`` and ``straight``: the flown path length and the straight distance from the start to the
  goal circle (px), and their ratio ``detour`` (1 is a straight flight);
* ``mean_speed``: path / steps (px per env step; the speed limits are 1.67-2.67);
* ``turning``: the total heading change per episode (degrees), and ``turn_fraction``, the share of
  decisions that turn (left or right);
* ``near_goal_path``: the path flown within 80 px of the goal (circling at the goal, as against
  detours on the way).

    python -m experiments.path_length [--results results results/paper] [--scenarios 200] [--action-repeat 5]
                                      [--models DQN-X SafeDQN-X DQN-X-without-shaping ...]

Outputs: ``path_length.json`` and ``path_length.md`` in the first ``--results`` folder.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

#: Distance from the goal within which the path counts as flown near the goal (px).
NEAR_GOAL = 80.0
MODELS = ("DQN-X", "SafeDQN-X")


def fly(model: Any, env_kwargs: dict[str, Any], scenarios: Sequence[tuple[int, dict[str, Any]]]) -> list[dict[str, Any]]:
    """One deterministic episode per scenario; the path measures of each."""
    from freeflight import FreeFlightEnv
    from freeflight.scenario import GOAL_RADIUS, HEADING_CHANGES, N_ACTIONS

    env = FreeFlightEnv(**env_kwargs)
    turning_actions = {a for a in range(N_ACTIONS) if HEADING_CHANGES[a % 3] != 0}
    episodes = []
    for seed, options in scenarios:
        obs, _ = env.reset(seed=seed, options=options)
        headings, turns, decisions = [env.ownship_state["heading"]], 0, 0
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            headings.append(env.ownship_state["heading"])
            turns, decisions = turns + (int(action) in turning_actions), decisions + 1
            if terminated or truncated:
                break
        trail = np.asarray(env.trail)
        segments = np.hypot(*np.diff(trail, axis=0).T)
        to_goal = np.hypot(*(trail[1:] - env.goal).T)
        path = float(segments.sum())
        straight = max(float(np.hypot(*(env.goal - trail[0]))) - GOAL_RADIUS, 1.0)
        steps = int(info["episode_env_steps"])
        episodes.append(
            {
                "seed": seed, "success": bool(info["is_success"]), "steps": steps, "path": path, "straight": straight,
                "detour": path / straight, "mean_speed": path / max(steps, 1),
                "turning": math.degrees(float(np.abs(np.diff(np.unwrap(headings))).sum())),
                "turn_fraction": turns / decisions, "near_goal_path": float(segments[to_goal < NEAR_GOAL].sum()),
            }
        )  # fmt: skip
    return episodes


def summarize(episodes: Sequence[dict[str, Any]]) -> dict[str, float]:
    """The success rate, and every measure's mean over the successful episodes."""
    successful = [e for e in episodes if e["success"]]
    summary = {"episodes": len(episodes), "success_rate": len(successful) / len(episodes)}
    for key in ("steps", "path", "straight", "detour", "mean_speed", "turning", "turn_fraction", "near_goal_path"):
        summary[key] = float(np.mean([e[key] for e in successful])) if successful else math.nan
    return summary


def study(results: Sequence[str], n_scenarios: int, action_repeat: int, models: Sequence[str] = MODELS) -> dict[str, Any]:
    """The pilot and every ``models`` run's selected checkpoint in each results folder, on the same scenarios."""
    import freeflight
    from freeflight.pilots import HeuristicPilot

    from experiments.evaluation import load_checkpoint
    from experiments.records import ResultsLayout, record_algorithm
    from experiments.settings import evaluation_env_kwargs

    scenarios = freeflight.paired_scenarios(n_scenarios, 10, 200_000)
    rows = [{"source": "heuristic pilot", "model": "heuristic pilot", "seed": None, "timesteps": None,
             **summarize(fly(HeuristicPilot(), {"n_routes": 10, "action_repeat": action_repeat}, scenarios))}]  # fmt: skip
    for folder in results:
        for record in ResultsLayout(folder).run_records():
            if record["model"] not in models or record["name"] != f"{record['model']}-seed{record['seed']}":
                continue
            model = load_checkpoint(folder, record["name"], record_algorithm(record), "selected")
            env_kwargs = {**evaluation_env_kwargs(record["env"]), "n_routes": 10, "action_repeat": action_repeat}
            row = {"source": folder, "model": record["model"], "seed": record["seed"], "timesteps": record["timesteps"]}
            rows.append({**row, **summarize(fly(model, env_kwargs, scenarios))})
            print(rows[-1], flush=True)
    return {"scenarios": n_scenarios, "routes": 10, "base_seed": 200_000, "action_repeat": action_repeat, "rows": rows}


def markdown(output: dict[str, Any]) -> str:
    lines = [
        "# Path length: where the env steps go",
        "",
        f"{output['scenarios']} paired scenarios with {output['routes']} routes (seeds from {output['base_seed']}), "
        f"action repeat {output['action_repeat']}, the selected checkpoints; means over the successful episodes. "
        f"Regenerate with `{output.get('command', 'python -m experiments.path_length')}`.",
        "",
        "| source | model | seed | budget | success | steps | path (px) | straight (px) | detour | speed (px/step) "
        f"| turning (deg) | turning decisions | path within {NEAR_GOAL:.0f} px of the goal |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in output["rows"]:
        budget = "" if r["timesteps"] is None else f"{r['timesteps'] / 1e6:.1f}M"
        seed = "" if r["seed"] is None else str(r["seed"])
        lines.append(
            f"| {r['source']} | {r['model']} | {seed} | {budget} | {100 * r['success_rate']:.1f}% | {r['steps']:.0f} | "
            f"{r['path']:.0f} | {r['straight']:.0f} | {r['detour']:.2f} | {r['mean_speed']:.2f} | {r['turning']:.0f} | "
            f"{100 * r['turn_fraction']:.0f}% | {r['near_goal_path']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    from experiments.records import ResultsLayout, write_json

    parser = argparse.ArgumentParser(prog="python -m experiments.path_length", description=__doc__.splitlines()[0])
    parser.add_argument("--results", nargs="+", default=["results", "results/paper"])
    parser.add_argument("--scenarios", type=int, default=200)
    parser.add_argument("--action-repeat", type=int, default=5)
    parser.add_argument("--models", nargs="+", default=list(MODELS), help="the studies' model names (default: the X models)")
    args = parser.parse_args(argv)
    results = [folder for folder in args.results if os.path.isdir(os.path.join(folder, "runs"))]
    if not results:
        raise SystemExit(f"none of {args.results} holds a runs/ folder")
    output = study(results, args.scenarios, args.action_repeat, args.models)
    output["command"] = " ".join(["python -m experiments.path_length", *(sys.argv[1:] if argv is None else argv)])
    layout = ResultsLayout(results[0])
    suffix = "" if args.action_repeat == 5 else f"_repeat{args.action_repeat}"
    write_json(layout.output(f"path_length{suffix}.json"), output)
    with open(layout.output(f"path_length{suffix}.md"), "w") as f:
        f.write(markdown(output))
    print(markdown(output))


if __name__ == "__main__":
    main()
