"""One multi-agent test scenario flown by a shared model: the data of the multi-agent study's figure.

The figure (:func:`experiments.figures.multi_agent.figure_scenario`) replays the scenario from its
seed and the actions recorded here, so it is drawn from this data alone; the safety values along the
trails are stored rounded to :data:`DECIMALS` places (the network's last bits depend on the CPU).
"""

from __future__ import annotations

from typing import Any

import freeflight
import numpy as np

#: Decimal places of the stored safety values.
DECIMALS = 4


def scenario_flight(model: Any, env_kwargs: dict[str, Any], n_aircraft: int, airspace_seed: int) -> dict[str, Any]:
    """Fly the airspace scenario ``airspace_seed`` of :func:`freeflight.parallel_env` with ``model`` on every
    aircraft; return the env's settings, the actions of every decision and each aircraft's safety values
    along its trail (one per trail point: the start, then each env step of a decision)."""
    env = freeflight.parallel_env(n_aircraft=n_aircraft, **env_kwargs)
    obs, _ = env.reset(seed=airspace_seed)
    repeat = env.settings.action_repeat
    values: list[list[float]] = [[] for _ in env.possible_agents]
    decisions: list[dict[str, int]] = []
    while env.agents:
        batch = np.stack([obs[agent] for agent in env.agents])
        explanation = model.explain(batch)
        for agent, value in zip(env.agents, np.atleast_1d(explanation.safety_value).tolist(), strict=True):
            i = env.possible_agents.index(agent)
            values[i] += [value] * (repeat if values[i] else repeat + 1)
        actions = dict(zip(env.agents, np.atleast_1d(explanation.action).tolist(), strict=True))
        decisions.append(actions)
        obs, _, _, _, _ = env.step(actions)
    trail_values = [
        np.round(np.asarray(v[: len(t)], dtype=np.float64), DECIMALS).tolist() for v, t in zip(values, env.trails, strict=True)
    ]
    return {
        "env": env_kwargs,
        "n_aircraft": n_aircraft,
        "airspace_seed": airspace_seed,
        "decisions": decisions,
        "trail_values": trail_values,
    }
