"""The multi-agent study's figure: one test scenario flown by shared SafeDQN-X, each trail coloured by
the safety value (from the data :func:`experiments.jobs.flights.scenario_flight` saved)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import freeflight
import numpy as np
from freeflight.rendering import draw_flights

from experiments.figures.common import plt, save_figure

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
        return save_figure(figure, results, FILE)


SCALING_FILE = "multi_agent_scaling.png"


def figure_scaling(data: Mapping[str, Any], results: str) -> str:
    """NMAC and success per flight against the aircraft count: each trained model's mean over seeds with
    the range over seeds (min to max), each pilot with its 95% interval over scenarios; into ``results``/figures."""
    entries = data["entries"]
    models = list(dict.fromkeys(e["model"] for e in entries))
    with plt.style.context("default"):
        figure, axes = plt.subplots(1, 2, figsize=(11, 4.2))
        for ax, measure, label in zip(
            axes, ("nmac_per_flight", "success_per_flight"), ("NMAC per flight (%)", "success per flight (%)"), strict=True
        ):
            for model in models:
                mine = [e for e in entries if e["model"] == model]
                counts = sorted({e["aircraft"] for e in mine})
                values = [[100 * e[measure] for e in mine if e["aircraft"] == n] for n in counts]
                if mine[0]["seed"] is None:  # a pilot: one evaluation per count
                    low = [100 * next(e for e in mine if e["aircraft"] == n)["ci"][measure][0] for n in counts]
                    high = [100 * next(e for e in mine if e["aircraft"] == n)["ci"][measure][1] for n in counts]
                    centre = [v[0] for v in values]
                    style = {"linestyle": "--", "marker": "s"}
                else:
                    low, high = [min(v) for v in values], [max(v) for v in values]
                    centre = [float(np.mean(v)) for v in values]
                    style = {"linestyle": "-", "marker": "o"}
                errors = np.array([np.subtract(centre, low), np.subtract(high, centre)])
                ax.errorbar(counts, centre, yerr=errors, capsize=3, label=model, **style)
            ax.set_xlabel("aircraft per airspace")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7)
        figure.suptitle(
            "shared models (training ends at 20 aircraft): mean over seeds with the range over seeds; "
            "pilots: 95% interval over scenarios",
            fontsize=9,
        )
        return save_figure(figure, results, SCALING_FILE)
