"""The heat maps' data: a safe and a dangerous state of the selected SafeDQN-X checkpoint, found on
seeded scenarios, with what both heads say there (``heatmaps.json``).

The figure (:func:`experiments.figures.paper.figure_heatmaps`) is drawn from this file alone, so that it
redraws byte for byte on any machine: the network's outputs depend on the CPU's float kernels in
their last bits, and they are stored rounded to :data:`DECIMALS` places, beyond what the figure shows.
Each state is kept as its scenario seed and the actions that led there, which replay it exactly.
"""

from __future__ import annotations

import glob
import os
from typing import Any

import numpy as np
from freeflight import FreeFlightEnv, paired_scenarios

from experiments.jobs.evaluation import load_checkpoint
from experiments.jobs.records import ResultsLayout, read_json, record_algorithm
from experiments.jobs.settings import evaluation_env_kwargs

#: The search for a safe and a dangerous state: scenarios, route count, base seed.
SEARCH = (30, 10, 600_000)
#: Decimal places of the stored network outputs.
DECIMALS = 4
FILE = "heatmaps.json"


def _rounded(values: Any) -> Any:
    return np.round(np.asarray(values, dtype=np.float64), DECIMALS).tolist()


def heatmap_states(results: str) -> dict[str, Any] | None:
    """Run the first selected SafeDQN-X checkpoint of ``results`` on the search scenarios and return the
    highest and the lowest safety value it met mid-flight, with both heads' outputs (None: no checkpoint)."""
    layout = ResultsLayout(results)
    selected = sorted(glob.glob(os.path.join(glob.escape(layout.root), "checkpoints", "SafeDQN-X-seed*.selected.zip")))
    if not selected:
        return None
    name = os.path.basename(selected[0]).removesuffix(".selected.zip")
    record = read_json(layout.run_record(name))
    model = load_checkpoint(results, name, record_algorithm(record))
    n, routes, base_seed = SEARCH
    env_kwargs = {**evaluation_env_kwargs(record["env"]), "n_routes": routes}
    env = FreeFlightEnv(**env_kwargs)
    visited = []  # (safety value, scenario seed, the actions before the state)
    for seed, options in paired_scenarios(n, routes, base_seed):
        obs, _ = env.reset(seed=seed, options=options)
        actions: list[int] = []
        for decision in range(200):
            explanation = model.explain(obs)
            goal_distance = np.hypot(env.ownship_state["x"] - env.goal[0], env.ownship_state["y"] - env.goal[1])
            if decision >= 5 and goal_distance > 80:  # mid-flight states: not the start, not the final approach
                visited.append((round(float(explanation.safety_value), DECIMALS), seed, list(actions)))
            actions.append(int(explanation.action))
            obs, _, terminated, truncated, _ = env.step(explanation.action)
            if terminated or truncated:
                break
    visited.sort(key=lambda item: item[:2])
    states = []
    for label, (_, seed, actions) in (("safe state", visited[-1]), ("dangerous state", visited[0])):
        obs, _ = env.reset(seed=seed, options={"n_routes": routes})
        for action in actions:
            obs, *_ = env.step(action)
        e = model.explain(obs)
        states.append(
            {
                "label": label,
                "seed": seed,
                "actions": actions,
                "safety_value": round(float(e.safety_value), DECIMALS),
                "threshold": round(float(e.threshold), DECIMALS),
                "q_goal": _rounded(e.q_goal),
                "q_safety": _rounded(e.q_safety),
                "total_probabilities": _rounded(e.total_probabilities),
                "goal_probabilities": _rounded(e.goal_probabilities),
                "safety_probabilities": _rounded(e.safety_probabilities),
                "temperature": e.temperature,
                "action": int(e.action),
                "goal_action": int(e.goal_action),
                "safety_action": int(e.safety_action),
            }
        )
    return {"run": name, "env": env_kwargs, "search": list(SEARCH), "states": states}
