"""The multi-agent study's figure: one test scenario flown by shared SafeDQN-X, each trail coloured by
the safety value (from the data :func:`experiments.jobs.flights.scenario_flight` saved)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import freeflight
import numpy as np
from freeflight.rendering import draw_flights

from experiments.figures.common import plt
from experiments.jobs.records import ResultsLayout

FILE = "multi_agent_scenario.png"


def figure_scenario(flight: Mapping[str, Any], results: str, title: str) -> str:
    """Replay the saved scenario's decisions and draw it into ``results``/figures."""
    env = freeflight.parallel_env(n_aircraft=flight["n_aircraft"], **flight["env"])
    env.reset(seed=flight["airspace_seed"])
    for actions in flight["decisions"]:
        env.step({agent: int(action) for agent, action in actions.items()})
    with plt.style.context("default"):
        figure, axes = plt.subplots(figsize=(6.4, 6))
        draw_flights(axes, env, [np.asarray(v, dtype=float) for v in flight["trail_values"]], "safety value V_g(x)")
        axes.set_title(title, fontsize=9)
        folder = ResultsLayout(results).figures
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, FILE)
        figure.tight_layout()
        figure.savefig(path, dpi=110)
        plt.close(figure)
    return path
