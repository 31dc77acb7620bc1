"""How FreeFlight's aircraft move: controlled aircraft, route traffic, and the distances between them.

The controlled aircraft's rules take a math namespace ``xp`` (:mod:`freeflight.backend`): NumPy arrays
of any batch shape (one row per airspace, or (airspaces, aircraft)) or the Python floats of one
aircraft, so the single env, the batched VecEnv and a multi-agent env step with the same lines.
Positions of route traffic are complex numbers ``x + 1j * y``: one array operation moves,
differences or measures them all.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from freeflight import scenario as sc
from freeflight.backend import ArrayMath, Math, Values

TWO_PI = 2 * math.pi
#: Where an unused route slot sits: never near anything, never the nearest.
FAR = 1e9
#: The exit step of an unused route slot.
NEVER = np.iinfo(np.int64).max // 2
#: Speed and heading change of each action (see :data:`freeflight.scenario.SPEED_CHANGES`).
SPEED_CHANGE = np.repeat(np.array(sc.SPEED_CHANGES, dtype=np.float64) * sc.SPEED_STEP, 3)
HEADING_CHANGE = np.tile(np.array(sc.HEADING_CHANGES, dtype=np.float64) * sc.HEADING_STEP, 3)


def advance_aircraft(
    x: Values,
    y: Values,
    speed: Values,
    heading: Values,
    speed_change: Values,
    heading_change: Values,
    speed_noise: Values,
    heading_noise: Values,
    xp: Math = ArrayMath,
) -> tuple[Values, Values, Values, Values, Values, Values]:
    """One env step of controlled aircraft: the action's change plus noise, speed kept in its range,
    heading wrapped to [0, 2 pi), position kept inside the airspace.

    :return: the new ``x, y, speed, heading`` and ``cos(heading), sin(heading)`` (the observation reuses them).
    """
    speed = xp.minimum(xp.maximum(speed + speed_change + speed_noise, sc.MIN_SPEED), sc.MAX_SPEED)
    heading = xp.mod(heading + heading_change + heading_noise, TWO_PI)
    cos, sin = xp.cos(heading), xp.sin(heading)
    x = xp.minimum(xp.maximum(x + speed * cos, 0.0), sc.AIRSPACE_SIZE)
    y = xp.minimum(xp.maximum(y + speed * sin, 0.0), sc.AIRSPACE_SIZE)
    return x, y, speed, heading, cos, sin


def distances(own: Values, others: np.ndarray, xp: Math = ArrayMath) -> np.ndarray:
    """Distances (px) from each aircraft at complex positions ``own`` (shape ``s``) to ``others`` (shape ``s + (m,)``)."""
    return np.abs(others - xp.column(own))


def exit_steps(remaining: np.ndarray, now: np.ndarray | int) -> np.ndarray:
    """The env step at which an intruder with ``remaining`` px to fly inside the airspace at step ``now`` leaves it.

    Exits are scheduled rather than detected, so the per-step work is one comparison. The 1e-9 px
    margin keeps a scheduled-in position strictly inside the airspace.
    """
    return now + np.floor((remaining - 1e-9) / sc.INTRUDER_SPEED).astype(np.int64) + 1


def velocity_features(velocity: np.ndarray) -> np.ndarray:
    """Velocities ``(..., 2)`` in px/step scaled to the observation's [0, 1], as complex numbers ``vx + 1j * vy``."""
    scaled = (velocity + sc.MAX_SPEED) / (2 * sc.MAX_SPEED)
    return scaled[..., 0] + 1j * scaled[..., 1]


class RouteTraffic:
    """Route intruders of ``n_rows`` independent airspaces: one intruder per route, flying it at a
    constant speed and re-entering at the route's start when it leaves the airspace.

    Row ``r`` holds ``counts[r]`` intruders in its first slots; unused slots sit at :data:`FAR` and
    never leave. All arrays are ``(n_rows, n_slots)``; the slots grow when a row needs more.

    :param n_rows: number of airspaces.
    :param n_slots: route slots to start with.
    """

    def __init__(self, n_rows: int, n_slots: int) -> None:
        self.counts = np.zeros(n_rows, dtype=np.int64)
        self.position = np.full((n_rows, n_slots), FAR, dtype=np.complex128)
        self.start = np.full((n_rows, n_slots), FAR, dtype=np.complex128)
        self.velocity = np.zeros((n_rows, n_slots), dtype=np.complex128)
        self.path = np.zeros((n_rows, n_slots))  # px from the route start to the airspace boundary
        self.exit_step = np.full((n_rows, n_slots), NEVER, dtype=np.int64)
        self.velocity_features = np.zeros((n_rows, n_slots), dtype=np.complex128)  # scaled for the observation
        self._min_count: int | None = 0
        self._flat_views()
        #: Cleared when an intruder may be due to re-enter; see :meth:`advance`.
        self._soonest_exit = -1

    @property
    def n_slots(self) -> int:
        return self.position.shape[1]

    @property
    def min_count(self) -> int:
        """The fewest intruders of any row."""
        if self._min_count is None:
            self._min_count = int(self.counts.min())
        return self._min_count

    def ensure_slots(self, n_slots: int) -> None:
        """Grow every row to at least ``n_slots`` route slots (the new ones unused)."""
        extra = n_slots - self.n_slots
        if extra <= 0:
            return
        rows = len(self.counts)

        def pad(array: np.ndarray, value: complex | float | int) -> np.ndarray:
            filler = np.full((rows, extra), value, dtype=array.dtype)
            return np.concatenate([array, filler], axis=1)

        self.position, self.start = pad(self.position, FAR), pad(self.start, FAR)
        self.velocity, self.path = pad(self.velocity, 0), pad(self.path, 0.0)
        self.exit_step, self.velocity_features = pad(self.exit_step, NEVER), pad(self.velocity_features, 0.0)
        self._flat_views()

    def __getstate__(self) -> dict[str, Any]:
        # The views are rebuilt on unpickling: a copied view would no longer see the arrays it was cut from.
        views = ("flat_position", "flat_velocity_features")
        return {key: value for key, value in self.__dict__.items() if key not in views}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._flat_views()

    def _flat_views(self) -> None:
        #: Flat views of the per-slot arrays, for gathering by flat (row * n_slots + slot) indices.
        self.flat_position = self.position.reshape(-1)
        self.flat_velocity_features = self.velocity_features.reshape(-1)
        self.row_offsets = (np.arange(len(self.counts)) * self.n_slots)[:, None]

    def positions(self, row: int) -> np.ndarray:
        """(n, 2) positions (px) of row ``row``'s intruders."""
        position = self.position[row, : self.counts[row]]
        return np.stack([position.real, position.imag], axis=1)

    def load(self, row: int, routes: np.ndarray, positions: np.ndarray, velocity: np.ndarray) -> None:
        """Put a scenario's traffic into ``row``: ``routes`` (n, 2, 2), ``positions`` (n, 2), ``velocity`` (n, 2), px."""
        n = len(routes)
        self.ensure_slots(n)
        self.counts[row] = n
        self._min_count = None
        self.position[row, :n] = positions[:, 0] + 1j * positions[:, 1]
        self.position[row, n:] = FAR
        self.start[row, :n] = routes[:, 0, 0] + 1j * routes[:, 0, 1]
        self.start[row, n:] = FAR
        self.velocity[row, :n] = velocity[:, 0] + 1j * velocity[:, 1]
        self.velocity[row, n:] = 0
        self.path[row, :n] = sc.exit_distance(routes[:, 0], velocity)
        self.exit_step[row, :n] = exit_steps(sc.exit_distance(positions, velocity), 0)
        self.exit_step[row, n:] = NEVER
        self.velocity_features[row, :n] = velocity_features(velocity)
        self._soonest_exit = -1

    def advance(self, t: np.ndarray | int, clock: int, active: np.ndarray | None = None) -> None:
        """Fly every intruder of the ``active`` rows (all when None) one env step; ``t`` is each row's
        env step after the move (one int for a single row), and ``clock`` counts the calls.

        An intruder whose exit step has come re-enters at its route's start. Re-entries are rare, so
        the full comparison runs only from the clock tick at which the soonest scheduled exit can fall.
        """
        if active is None:
            self.position += self.velocity
        else:
            np.add(self.position, self.velocity, out=self.position, where=active[:, None])
        if clock < self._soonest_exit:
            return
        t_column = np.reshape(t, (-1, 1))
        due = self.exit_step <= t_column
        if due.any():
            rows, cols = np.nonzero(due)
            self.position[rows, cols] = self.start[rows, cols]
            self.exit_step[rows, cols] = exit_steps(self.path[rows, cols], t_column[rows, 0])
            self._soonest_exit = clock + 1  # with many rows there is a re-entry at almost every tick
        else:
            # Rows advance together, one step per tick (a stopped row only makes this estimate early).
            self._soonest_exit = clock + int((self.exit_step - t_column).min())
