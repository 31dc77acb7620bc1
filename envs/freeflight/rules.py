"""FreeFlight's outcome and reward rules: what one env step means for each controlled aircraft.

They read only the distances (to the nearest other aircraft and to the goal), so they hold for any
batch shape: a row per airspace, or an (airspace, aircraft) grid in a multi-agent env, where an NMAC
between two controlled aircraft shows in both their nearest distances.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from freeflight import scenario as sc
from freeflight.backend import ArrayMath, Math
from freeflight.settings import FreeFlightSettings


class StepOutcome(NamedTuple):
    """What happened to each aircraft in one env step (bool arrays; an inactive aircraft has none of them)."""

    collision: np.ndarray  # NMAC: terminal
    conflict: np.ndarray  # loss of separation, no collision
    reach: np.ndarray  # at the goal, no collision (it may be in conflict too)
    plain: np.ndarray  # none of the above: the step penalty applies


def classify(
    nearest: np.ndarray, goal_distance: np.ndarray, active: np.ndarray | None = None, xp: Math = ArrayMath
) -> StepOutcome:
    """The outcome of an env step from each aircraft's distance (px) to its nearest other aircraft and to its goal.

    :param active: aircraft that flew this step (None: all of them).
    :param xp: the math namespace (:mod:`freeflight.backend`).
    """
    collision = nearest < sc.NMAC_DISTANCE
    if active is not None:
        collision &= active
    no_collision = xp.logical_not(collision) if active is None else active & xp.logical_not(collision)
    conflict = no_collision & (nearest < sc.CONFLICT_DISTANCE)
    reach = no_collision & (goal_distance < sc.GOAL_RADIUS)
    plain = no_collision & xp.logical_not(conflict | reach)
    return StepOutcome(collision, conflict, reach, plain)


def reward_parts(settings: FreeFlightSettings, outcome: StepOutcome) -> tuple[np.ndarray, np.ndarray]:
    """The goal and safety parts of one env step's reward (the reward-split protocol: total = goal + safety).

    Goal reached: ``goal_reward`` (goal part). Collision: ``collision_penalty`` (safety part, and no goal
    reward that step). Conflict: ``conflict_penalty`` (safety part). Any other step: ``step_penalty``
    (goal part).
    """
    safety = settings.collision_penalty * outcome.collision + settings.conflict_penalty * outcome.conflict
    goal = settings.goal_reward * outcome.reach + settings.step_penalty * outcome.plain
    return goal, safety


def progress_shaping(settings: FreeFlightSettings, distance_before: np.ndarray, distance_after: np.ndarray) -> np.ndarray:
    """Potential-based shaping of the goal part for one decision (Ng et al., 1999): it telescopes over an episode."""
    return settings.progress_reward * (distance_before - distance_after) / sc.AIRSPACE_SIZE


def goal_distance(
    x: np.ndarray, y: np.ndarray, goal_x: np.ndarray, goal_y: np.ndarray, xp: Math = ArrayMath
) -> np.ndarray:
    """Distance (px) from each aircraft to its goal."""
    return xp.hypot(x - goal_x, y - goal_y)
