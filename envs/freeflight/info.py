"""FreeFlight's ``info`` schema and the building of the per-env info dicts, defined once for every FreeFlight env."""

from __future__ import annotations

from typing import Any

import numpy as np

from freeflight.rules import DecisionResult

#: The keys of every FreeFlight ``info``, in order. The reward parts follow the reward-split protocol:
#: ``reward == goal_reward + safety_reward``. Counts are env steps within this decision, except
#: ``episode_env_steps``; distances are px (``intruder_distance``: to the nearest other aircraft).
INFO_KEYS = (
    "safety_reward",
    "goal_reward",
    "is_collision",
    "is_conflict",
    "is_success",
    "conflict_steps",
    "env_steps",
    "episode_env_steps",
    "goal_distance",
    "intruder_distance",
    "n_routes",
)
#: The outcome keys: ``is_conflict`` is True when any env step of the decision was in conflict (a
#: collision step counts as in conflict), ``is_success`` when the goal was reached.
OUTCOME_KEYS = ("is_collision", "is_conflict", "is_success")


def info_dict(**values: Any) -> dict[str, Any]:
    """An info dict with exactly the keys of :data:`INFO_KEYS`, in their order."""
    if set(values) != set(INFO_KEYS):
        raise KeyError(f"an info needs exactly the keys {INFO_KEYS}; got {sorted(values)}")
    return {key: values[key] for key in INFO_KEYS}


class InfoBuilder:
    """Builds the info dicts of ``n_rows`` rows, cheaply enough for thousands of rows per step.

    A decision of the common case has the same outcome values in every row, so each row's dict starts
    as a copy of a per-row template that holds them (copying a dict is much cheaper than building
    one) and only the distances, the step count and the rows that differ are written.

    :param typical_goal_reward: the goal part of a decision of the common case.
    :param action_repeat: env steps per decision.
    :param shaped: whether the goal part varies from row to row in the common case (progress shaping).
    """

    def __init__(self, n_rows: int, typical_goal_reward: float, action_repeat: int, shaped: bool) -> None:
        common = info_dict(
            safety_reward=0.0, goal_reward=typical_goal_reward, is_collision=False, is_conflict=False, is_success=False,
            conflict_steps=0, env_steps=action_repeat, episode_env_steps=0, goal_distance=0.0, intruder_distance=0.0,
            n_routes=0,
        )  # fmt: skip
        self._templates = [dict(common) for _ in range(n_rows)]
        self._shaped = shaped

    def set_route_count(self, row: int, n_routes: int) -> None:
        self._templates[row]["n_routes"] = n_routes

    @staticmethod
    def reset_info(goal_distance: float, intruder_distance: float, n_routes: int) -> dict[str, Any]:
        """The info that ``reset`` returns: no reward, no event, no step yet."""
        return info_dict(
            safety_reward=0.0, goal_reward=0.0, is_collision=False, is_conflict=False, is_success=False, conflict_steps=0,
            env_steps=0, episode_env_steps=0, goal_distance=goal_distance, intruder_distance=intruder_distance,
            n_routes=n_routes,
        )  # fmt: skip

    def build(
        self, result: DecisionResult, episode_env_steps: np.ndarray, goal_distance: np.ndarray, intruder_distance: np.ndarray
    ) -> list[dict[str, Any]]:
        """One info dict per row, after a decision (``episode_env_steps`` and the distances are the rows' state after it)."""
        infos = list(map(dict.copy, self._templates))
        if self._shaped:
            for info, steps, goal, near, goal_part in zip(
                infos, episode_env_steps.tolist(), goal_distance.tolist(), intruder_distance.tolist(),
                result.goal_part.tolist(), strict=True,
            ):  # fmt: skip
                info["episode_env_steps"] = steps
                info["goal_distance"] = goal
                info["intruder_distance"] = near
                info["goal_reward"] = goal_part
        else:
            for info, steps, goal, near in zip(
                infos, episode_env_steps.tolist(), goal_distance.tolist(), intruder_distance.tolist(), strict=True
            ):
                info["episode_env_steps"] = steps
                info["goal_distance"] = goal
                info["intruder_distance"] = near
        rows = np.flatnonzero(result.irregular)
        if len(rows):
            columns = zip(
                rows.tolist(), result.safety_part[rows].tolist(), result.goal_part[rows].tolist(),
                result.collided[rows].tolist(), result.reached[rows].tolist(), result.conflict_steps[rows].tolist(),
                result.env_steps[rows].tolist(), strict=True,
            )  # fmt: skip
            for row, safety_part, goal_part, collided, reached, conflict_steps, env_steps in columns:
                info = infos[row]
                info["safety_reward"] = safety_part
                info["goal_reward"] = goal_part
                info["is_collision"] = collided
                info["is_conflict"] = conflict_steps > 0
                info["is_success"] = reached
                info["conflict_steps"] = conflict_steps
                info["env_steps"] = env_steps
        return infos

    def build_one(
        self, result: DecisionResult, episode_env_steps: int, goal_distance: float, intruder_distance: float
    ) -> dict[str, Any]:
        """The info dict of a one-row core, whose ``result`` holds Python scalars."""
        info = self._templates[0].copy()
        info["safety_reward"] = result.safety_part
        info["goal_reward"] = result.goal_part
        info["is_collision"] = result.collided
        info["is_conflict"] = result.conflict_steps > 0
        info["is_success"] = result.reached
        info["conflict_steps"] = result.conflict_steps
        info["env_steps"] = result.env_steps
        info["episode_env_steps"] = episode_env_steps
        info["goal_distance"] = goal_distance
        info["intruder_distance"] = intruder_distance
        return info
