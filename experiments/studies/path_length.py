"""Why do our agents fly longer than the paper's? Env steps to the goal, taken apart.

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

    python -m experiments path_length [--results results results/paper] [--scenarios 200] [--action-repeat 5]
                                      [--models DQN-X SafeDQN-X DQN-X-without-shaping ...]

The flights run in this process (single envs, one episode at a time), not as jobs. Outputs:
``path_length.json`` and ``path_length.md`` in the first ``--results`` folder (``path_length_repeat<n>``
at another action repeat).
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import freeflight
import numpy as np
from freeflight.pilots import HeuristicPilot

from experiments.analysis.formatting import percent
from experiments.jobs.evaluation import load_checkpoint
from experiments.jobs.paths import NEAR_GOAL, fly
from experiments.jobs.records import ResultsLayout, record_algorithm
from experiments.jobs.settings import evaluation_env_kwargs
from experiments.studies.common import TEST_SCENARIOS, X_MODELS
from experiments.studies.study import Study


def summarize(episodes: Sequence[dict[str, Any]]) -> dict[str, float]:
    """The success rate, and every measure's mean over the successful episodes."""
    successful = [e for e in episodes if e["success"]]
    summary = {"episodes": len(episodes), "success_rate": len(successful) / len(episodes)}
    for key in ("steps", "path", "straight", "detour", "mean_speed", "turning", "turn_fraction", "near_goal_path"):
        summary[key] = float(np.mean([e[key] for e in successful])) if successful else math.nan
    return summary


def study(results: Sequence[str], n_scenarios: int, action_repeat: int, models: Sequence[str] = X_MODELS) -> dict[str, Any]:
    """The pilot and every ``models`` run's selected checkpoint in each results folder, on the same scenarios."""
    routes, base_seed = TEST_SCENARIOS.n_routes, TEST_SCENARIOS.base_seed
    assert routes is not None  # the test scenarios have a route count
    scenarios = freeflight.paired_scenarios(n_scenarios, routes, base_seed)
    rows = [
        {
            "source": "heuristic pilot",
            "model": "heuristic pilot",
            "seed": None,
            "timesteps": None,
            **summarize(fly(HeuristicPilot(), {"n_routes": routes, "action_repeat": action_repeat}, scenarios)),
        }
    ]
    for folder in results:
        for record in ResultsLayout(folder).run_records():
            if record["model"] not in models or record["name"] != f"{record['model']}-seed{record['seed']}":
                continue
            model = load_checkpoint(folder, record["name"], record_algorithm(record), "selected")
            env_kwargs = {**evaluation_env_kwargs(record["env"]), "n_routes": routes, "action_repeat": action_repeat}
            row = {"source": folder, "model": record["model"], "seed": record["seed"], "timesteps": record["timesteps"]}
            rows.append({**row, **summarize(fly(model, env_kwargs, scenarios))})
            print(rows[-1], flush=True)
    return {"scenarios": n_scenarios, "routes": routes, "base_seed": base_seed, "action_repeat": action_repeat, "rows": rows}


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
            f"| {r['source']} | {r['model']} | {seed} | {budget} | {percent(r['success_rate'])} | {r['steps']:.0f} | "
            f"{r['path']:.0f} | {r['straight']:.0f} | {r['detour']:.2f} | {r['mean_speed']:.2f} | {r['turning']:.0f} | "
            f"{percent(r['turn_fraction'], digits=0)} | {r['near_goal_path']:.0f} |"
        )
    return "\n".join(lines) + "\n"


class PathLengthStudy(Study):
    __doc__ = __doc__
    name = "path_length"
    stages = ("evaluate", "table")
    jobs = False
    #: --results takes several folders; the outputs go to the first.
    results = ("results", os.path.join("results", "paper"))

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--scenarios", type=int, default=200)
        parser.add_argument("--action-repeat", type=int, default=5)
        parser.add_argument(
            "--models", nargs="+", default=list(X_MODELS), help="the studies' model names (default: the X models)"
        )

    def check(self, parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
        with_runs = [folder for folder in args.folders if os.path.isdir(os.path.join(folder, "runs"))]
        if "evaluate" in args.stages and not with_runs:
            parser.error(f"none of {args.folders} holds a runs/ folder")
        args.folders = with_runs or args.folders
        args.results = args.folders[0]

    def output(self, args: argparse.Namespace) -> str:
        suffix = "" if args.action_repeat == 5 else f"_repeat{args.action_repeat}"
        return f"path_length{suffix}"

    def measure(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> dict[str, Any]:
        output = study(args.folders, args.scenarios, args.action_repeat, args.models)
        output["command"] = args.command
        return {f"{self.output(args)}.json": output}

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (f"{self.output(args)}.json",)

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {f"{self.output(args)}.md": markdown(outputs[f"{self.output(args)}.json"])}


STUDY = PathLengthStudy()
