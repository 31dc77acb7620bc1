"""Flights measured for their path: where the env steps of an episode go (path length, detours, turning, speed)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from freeflight import FreeFlightEnv
from freeflight.scenario import GOAL_RADIUS, HEADING_CHANGES, N_ACTIONS

#: Distance from the goal within which the path counts as flown near the goal (px).
NEAR_GOAL = 80.0


def fly(model: Any, env_kwargs: dict[str, Any], scenarios: Sequence[tuple[int, dict[str, Any]]]) -> list[dict[str, Any]]:
    """One deterministic episode per scenario; the path measures of each (see :mod:`experiments.studies.path_length`)."""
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
                "seed": seed,
                "success": bool(info["is_success"]),
                "steps": steps,
                "path": path,
                "straight": straight,
                "detour": path / straight,
                "mean_speed": path / max(steps, 1),
                "turning": math.degrees(float(np.abs(np.diff(np.unwrap(headings))).sum())),
                "turn_fraction": turns / decisions,
                "near_goal_path": float(segments[to_goal < NEAR_GOAL].sum()),
            }
        )
    return episodes
