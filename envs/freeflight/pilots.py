"""A hand-written pilot: a baseline that needs no training, with SB3's ``predict`` signature."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from freeflight import scenario as sc
from freeflight.checks import checked_bool, checked_finite, checked_int
from freeflight.observation import OWN_FEATURES, observation_size


class HeuristicPilot:
    """Fly straight at the goal at full speed; turn away from, and slow for, an intruder that comes close in front.

    It reads a ``"knn"`` observation with absolute positions (the registered default), so it works
    wherever an SB3 model does: ``action, _ = pilot.predict(obs)``.

    :param k_neighbors: intruders in the observation.
    :param avoid_distance: px within which an intruder ahead triggers avoidance.
    :param neighbour_mask: whether the observation carries the neighbour mask (``neighbour_mask=True`` envs).
    """

    def __init__(self, k_neighbors: int = 3, avoid_distance: float = 60.0, neighbour_mask: bool = False) -> None:
        self.k_neighbors = checked_int("k_neighbors", k_neighbors, minimum=1)
        self.neighbour_mask = checked_bool("neighbour_mask", neighbour_mask)
        self.avoid_distance = checked_finite("avoid_distance", avoid_distance, "a finite distance >= 0 (px)")
        if self.avoid_distance < 0:
            raise ValueError(f"avoid_distance must be a finite distance >= 0 (px), got {avoid_distance!r}")

    def act(self, obs: np.ndarray) -> int:
        own = obs[-OWN_FEATURES:]
        x, y = own[0] * sc.AIRSPACE_SIZE, own[1] * sc.AIRSPACE_SIZE
        heading = own[5] * 2 * math.pi
        goal_x, goal_y = own[6] * sc.AIRSPACE_SIZE, own[7] * sc.AIRSPACE_SIZE
        bearing = _wrap(math.atan2(goal_y - y, goal_x - x) - heading)
        speed, turn = 2, 1 if abs(bearing) < sc.HEADING_STEP else (0 if bearing > 0 else 2)
        nearest = obs[:4].astype(np.float64) * sc.AIRSPACE_SIZE
        dx, dy = nearest[0] - x, nearest[1] - y
        if math.hypot(dx, dy) < self.avoid_distance:
            relative = _wrap(math.atan2(dy, dx) - heading)
            if abs(relative) < math.pi / 2:  # ahead: turn away from its side and slow down
                speed, turn = 0, 2 if relative > 0 else 0
        return 3 * speed + turn

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any | None]:
        """SB3-style prediction for one observation or a batch.

        :param observation: one ``"knn"`` observation (4k + 8,) or a batch (n, 4k + 8), finite; 5k + 8 values
            with the neighbour mask.
        """
        size = observation_size(self.k_neighbors, self.neighbour_mask)
        try:
            obs = np.asarray(observation, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"observation must be numbers of shape ({size},) or (n, {size}), got {observation!r}") from None
        if obs.ndim not in (1, 2) or obs.shape[-1] != size:
            raise ValueError(
                f"observation must have shape ({size},) or (n, {size}) (a 'knn' observation with k_neighbors="
                f"{self.k_neighbors}, neighbour_mask={self.neighbour_mask}), got {obs.shape}"
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation must be finite, got non-finite values")
        if obs.ndim == 1:
            return np.array(self.act(obs)), None
        return np.array([self.act(o) for o in obs]), None


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi
