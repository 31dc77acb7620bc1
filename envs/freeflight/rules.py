"""FreeFlight's outcome and reward rules: what one env step means for each controlled aircraft, and
how a decision (``action_repeat`` env steps) sums them.

They read only the distances (to the nearest other aircraft and to the goal), so they hold for any
batch shape: a row per airspace, or an (airspace, aircraft) grid in a multi-agent env, where an NMAC
between two controlled aircraft shows in both their nearest distances. Each takes the math namespace
``xp`` of :mod:`freeflight.backend` (arrays, or the Python scalars of one aircraft).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from freeflight import scenario as sc
from freeflight.backend import ArrayMath, Math, Values
from freeflight.dynamics import FAR
from freeflight.settings import FreeFlightSettings


class StepOutcome(NamedTuple):
    """What happened to each aircraft in one env step (bools, one per aircraft; an inactive aircraft has none of them)."""

    collision: Values  # NMAC: terminal
    conflict: Values  # loss of separation, no collision
    reach: Values  # at the goal, no collision (it may be in conflict too)
    plain: Values  # none of the above: the step penalty applies


def classify(nearest: Values, goal_distance: Values, active: Values | None = None, xp: Math = ArrayMath) -> StepOutcome:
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


def reward_parts(settings: FreeFlightSettings, outcome: StepOutcome) -> tuple[Values, Values]:
    """The goal and safety parts of one env step's reward (the reward-split protocol: total = goal + safety).

    Goal reached: ``goal_reward`` (goal part). Collision: ``collision_penalty`` (safety part, and no goal
    reward that step). Conflict: ``conflict_penalty`` (safety part). Any other step: ``step_penalty``
    (goal part).
    """
    collision, conflict, reach, plain = outcome
    safety = settings.collision_penalty * collision + settings.conflict_penalty * conflict
    goal = settings.goal_reward * reach + settings.step_penalty * plain
    return goal, safety


def progress_shaping(settings: FreeFlightSettings, distance_before: Values, distance_after: Values) -> Values:
    """Potential-based shaping of the goal part for one decision (Ng et al., 1999): it telescopes over an episode."""
    return settings.progress_reward * (distance_before - distance_after) / sc.AIRSPACE_SIZE


def goal_distance(x: Values, y: Values, goal_x: Values, goal_y: Values, xp: Math = ArrayMath) -> Values:
    """Distance (px) from each aircraft to its goal."""
    return xp.hypot(x - goal_x, y - goal_y)


class DecisionResult(NamedTuple):
    """What one decision gave each aircraft: arrays of shape (rows,), or scalars for one aircraft."""

    goal_part: Values
    safety_part: Values
    collided: Values
    reached: Values
    conflict_steps: Values  # env steps in conflict (a collision step counts)
    env_steps: Values  # env steps flown in this decision
    terminated: Values  # collided or reached
    truncated: Values  # at the step limit, not terminated
    #: Not the common case (every env step flown, none in conflict, no collision, goal not reached).
    irregular: Values


class DecisionTotals:
    """The running totals of one decision, env step by env step: rewards are summed over the repeat,
    and an aircraft stops at a collision, at its goal or at the step limit.

    :param settings: the env settings.
    :param n: number of aircraft.
    :param xp: the math namespace.
    :param active: the aircraft that fly this decision (None: all of them); the others fly no env step.
    """

    goal_part: Values
    safety_part: Values
    conflict_steps: Values
    env_steps: Values
    collided: Values
    reached: Values
    irregular: Values
    #: The aircraft still flying this decision (None: all of them).
    active: Values | None

    def __init__(self, settings: FreeFlightSettings, n: int, xp: Math = ArrayMath, active: Values | None = None) -> None:
        self.settings, self.xp = settings, xp
        (self.goal_part, self.safety_part, self.conflict_steps, self.env_steps, self.collided, self.reached,
         self.irregular) = xp.decision_totals(n)  # fmt: skip
        self.active = active

    def add(self, outcome: StepOutcome, t: Values) -> bool:
        """Count one env step that ended at episode step ``t``; return whether any aircraft still flies."""
        xp, active = self.xp, self.active
        collision, conflict, reach, plain = outcome
        goal, safety = reward_parts(self.settings, outcome)
        self.goal_part += goal
        self.safety_part += safety
        self.conflict_steps += collision | conflict
        self.env_steps += 1 if active is None else active
        self.collided |= collision
        self.reached |= reach
        self.irregular |= xp.logical_not(plain)
        stopped = collision | reach | (t >= self.settings.max_steps)
        if not xp.any(stopped):
            return True
        flying = xp.logical_not(stopped)
        self.active = flying if active is None else active & flying
        return xp.any(self.active)

    def result(self, distance_before: Values, distance_after: Values, t: Values) -> DecisionResult:
        """The decision's result, with the progress shaping from the goal distances before and after it."""
        settings, xp = self.settings, self.xp
        if settings.action_repeat > 1:  # an aircraft that stopped early flew fewer env steps than the common case
            self.irregular |= self.env_steps != settings.action_repeat
        if settings.progress_reward != 0.0:
            self.goal_part += progress_shaping(settings, distance_before, distance_after)
        terminated = self.collided | self.reached
        truncated = xp.logical_not(terminated) & (t >= settings.max_steps)
        return DecisionResult(
            self.goal_part, self.safety_part, self.collided, self.reached, self.conflict_steps, self.env_steps,
            terminated, truncated, self.irregular,
        )  # fmt: skip


def typical_goal_part(settings: FreeFlightSettings) -> float:
    """The goal part of a decision of the common case (before any progress shaping), summed as a decision sums it."""
    totals, plain = DecisionTotals(settings, 1), classify(np.full(1, FAR), np.full(1, FAR))
    for _ in range(settings.action_repeat):
        totals.add(plain, np.zeros(1, dtype=np.int64))
    return float(totals.goal_part[0])
