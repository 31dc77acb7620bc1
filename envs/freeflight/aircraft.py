"""The controlled aircraft that a FreeFlight core flies: their state, and one env step of it by the rules.

:class:`Fleet` holds any number of aircraft in NumPy arrays (one row each: the airspaces of a VecEnv,
or every aircraft of the multi-agent airspaces); :class:`Ownship` holds one aircraft in Python floats,
which for a single env is several times cheaper than arrays of one element. Both move by the same
rule, :func:`freeflight.dynamics.advance_aircraft`, and describe themselves to the observation by the
same :func:`freeflight.observation.own_features`; the decision loop (:func:`freeflight.core.play_decision`)
flies either.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from freeflight.backend import ArrayMath, ScalarMath
from freeflight.dynamics import HEADING_CHANGE, SPEED_CHANGE, advance_aircraft
from freeflight.observation import own_features
from freeflight.rules import goal_distance

#: Speed and heading change of each action, as Python floats (for :class:`Ownship`).
SPEED_CHANGES, HEADING_CHANGES = SPEED_CHANGE.tolist(), HEADING_CHANGE.tolist()


class Fleet:
    """``n`` controlled aircraft in arrays: position (px), speed (px/step), heading (radians) with its
    cosine and sine (the dynamics compute them, the observation reuses them), goal, the distance to it,
    env steps flown in the current flight, and every env step's noise, drawn up front.

    :param n: number of aircraft (rows).
    :param max_steps: env steps of a flight (the noise it holds).
    """

    xp = ArrayMath

    def __init__(self, n: int, max_steps: int) -> None:
        self.n = n
        self.x, self.y, self.speed, self.heading = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
        self.cos, self.sin = np.ones(n), np.zeros(n)
        self.goal_x, self.goal_y, self.goal_distance = np.zeros(n), np.zeros(n), np.zeros(n)
        self.t = np.zeros(n, dtype=np.int64)
        self._max_steps = max_steps
        steps = max_steps + 1  # one spare step: a row that has stopped may read it, harmlessly
        # The flights' noise, (row, step) flattened: one gather per env step.
        self._speed_noise, self._heading_noise = np.zeros(n * steps), np.zeros(n * steps)
        self._noise_base = np.arange(n) * steps

    def start(self, row: int, position: Any, speed: float, heading: float, goal: Any, noise: np.ndarray) -> None:
        """Start ``row`` on a new flight: ``position`` and ``goal`` (2,) px, ``noise`` (max_steps, 2)."""
        self.x[row], self.y[row] = position
        self.speed[row], self.heading[row] = speed, heading
        self.cos[row], self.sin[row] = np.cos(self.heading[row]), np.sin(self.heading[row])
        self.goal_x[row], self.goal_y[row] = goal
        self.t[row] = 0
        start = row * (self._max_steps + 1)
        self._speed_noise[start : start + self._max_steps] = noise[:, 0]
        self._heading_noise[start : start + self._max_steps] = noise[:, 1]

    def measure_goal(self, rows: np.ndarray | None = None) -> None:
        """Every aircraft's distance to its goal, as it is now; or that of the aircraft of ``rows`` only."""
        if rows is None:
            self.goal_distance = goal_distance(self.x, self.y, self.goal_x, self.goal_y, ArrayMath)
            return
        self.goal_distance = self.goal_distance.copy()
        self.goal_distance[rows] = goal_distance(self.x[rows], self.y[rows], self.goal_x[rows], self.goal_y[rows], ArrayMath)

    def fly(self, speed_change: np.ndarray, heading_change: np.ndarray, active: np.ndarray | None) -> None:
        """One env step of every ``active`` aircraft (all when None); the others keep their state."""
        index = self._noise_base + self.t
        moved = advance_aircraft(
            self.x, self.y, self.speed, self.heading, speed_change, heading_change,
            self._speed_noise[index], self._heading_noise[index], ArrayMath,
        )  # fmt: skip
        if active is None:
            self.x, self.y, self.speed, self.heading, self.cos, self.sin = moved
            self.t += 1
        else:
            where = np.where
            self.x, self.y, self.speed, self.heading, self.cos, self.sin = (
                where(active, new, old)
                for new, old in zip(moved, (self.x, self.y, self.speed, self.heading, self.cos, self.sin), strict=True)
            )
            self.t += active
        self.goal_distance = goal_distance(self.x, self.y, self.goal_x, self.goal_y, ArrayMath)

    def write_features(self, out: np.ndarray, index: np.ndarray | slice, relative: bool) -> None:
        """The own 8 features of the aircraft of ``index`` (``slice(None)``: all, without gathering them) into ``out``
        (len(index), 8)."""
        features = own_features(
            self.x[index], self.y[index], self.speed[index], self.heading[index], self.cos[index], self.sin[index],
            self.goal_x[index], self.goal_y[index], relative,
        )  # fmt: skip
        for column, feature in enumerate(features):
            out[:, column] = feature

    def state(self, row: int) -> dict[str, float]:
        """Aircraft ``row``'s x, y (px), speed (px/step) and heading (radians)."""
        return {"x": float(self.x[row]), "y": float(self.y[row]), "speed": float(self.speed[row]),
                "heading": float(self.heading[row])}  # fmt: skip

    def goal(self, row: int) -> np.ndarray:
        """Aircraft ``row``'s goal (2,) px."""
        return np.array([self.goal_x[row], self.goal_y[row]])

    def positions(self, rows: slice | np.ndarray) -> np.ndarray:
        """(n, 2) positions (px) of the aircraft of ``rows``."""
        return np.stack([self.x[rows], self.y[rows]], axis=1)


class Ownship:
    """One controlled aircraft in Python floats: the state of :class:`Fleet`'s rows, for one aircraft.

    :param max_steps: env steps of a flight.
    """

    xp = ScalarMath

    def __init__(self, max_steps: int) -> None:
        self.n = 1
        self.x = self.y = self.speed = self.heading = self.sin = self.goal_x = self.goal_y = self.goal_distance = 0.0
        self.cos = 1.0
        self.t = 0
        self._noise: list[list[float]] = []

    def start(self, position: Any, speed: float, heading: float, goal: Any, noise: np.ndarray) -> None:
        """Start a new flight: ``position`` and ``goal`` (2,) px, ``noise`` (max_steps, 2)."""
        self.x, self.y = float(position[0]), float(position[1])
        self.speed, self.heading = float(speed), float(heading)
        self.cos, self.sin = ScalarMath.cos(self.heading), ScalarMath.sin(self.heading)
        self.goal_x, self.goal_y = float(goal[0]), float(goal[1])
        self.t = 0
        self._noise = noise.tolist()
        self.goal_distance = goal_distance(self.x, self.y, self.goal_x, self.goal_y, ScalarMath)

    def measure_goal(self) -> None:
        self.goal_distance = goal_distance(self.x, self.y, self.goal_x, self.goal_y, ScalarMath)

    def fly(self, speed_change: float, heading_change: float, active: Any = None) -> None:
        """One env step (a single aircraft is active whenever it is flown)."""
        speed_noise, heading_noise = self._noise[self.t]
        self.x, self.y, self.speed, self.heading, self.cos, self.sin = advance_aircraft(
            self.x, self.y, self.speed, self.heading, speed_change, heading_change, speed_noise, heading_noise, ScalarMath
        )
        self.t += 1
        self.goal_distance = goal_distance(self.x, self.y, self.goal_x, self.goal_y, ScalarMath)

    def features(self, relative: bool) -> tuple[float, ...]:
        """The own 8 features."""
        return own_features(self.x, self.y, self.speed, self.heading, self.cos, self.sin, self.goal_x, self.goal_y, relative)

    def state(self) -> dict[str, float]:
        """The x, y (px), speed (px/step) and heading (radians)."""
        return {"x": self.x, "y": self.y, "speed": self.speed, "heading": self.heading}

    def goal(self) -> np.ndarray:
        """The goal (2,) px."""
        return np.array([self.goal_x, self.goal_y])
