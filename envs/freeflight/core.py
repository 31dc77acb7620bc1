"""The FreeFlight core: independent airspaces, each one controlled aircraft (the ownship) among route
traffic, and the one step loop that plays them by the rules.

:class:`FreeFlightCore` holds ``n_rows`` airspaces in arrays (:class:`~freeflight.FreeFlightVecEnv`);
:class:`SingleFlightCore` holds one, its ownship in Python floats (:class:`~freeflight.FreeFlightEnv`).
Both run the same :meth:`FreeFlightCore.step` and observation code, on the shared pieces: the dynamics
(:mod:`freeflight.dynamics`), the outcome and reward rules (:mod:`freeflight.rules`), the observation
(:mod:`freeflight.observation`), the info schema (:mod:`freeflight.info`) and the scenario drawing
(:mod:`freeflight.scenario`, :func:`draw_scenario`). The random generators stay with the envs: the
core is told which scenario each row plays.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from freeflight import scenario as sc
from freeflight.backend import ArrayMath, Math, ScalarMath
from freeflight.dynamics import FAR, HEADING_CHANGE, SPEED_CHANGE, RouteTraffic, advance_aircraft, distances
from freeflight.info import InfoBuilder
from freeflight.observation import nearest_slots, observation_size, own_features, write_others
from freeflight.rules import DecisionResult, DecisionTotals, classify, goal_distance, typical_goal_part
from freeflight.settings import FreeFlightSettings


def draw_scenario(settings: FreeFlightSettings, rng: np.random.Generator, options: dict[str, Any] | None) -> sc.Scenario:
    """What ``reset(options=...)`` draws from an env's generator: the route count, the scenario, then any hand placement."""
    return sc.draw_episode(
        rng, settings.n_routes_range, options, settings.catalogue, settings.random_routes, settings.max_steps,
        settings.noise, fixed_count=settings.fixed_route_count,
    )  # fmt: skip


class FreeFlightCore:
    """The state of ``n_rows`` FreeFlight airspaces, in arrays, and the rules that step them.

    Every row must be loaded (:meth:`load`) before the first :meth:`step`. A row whose episode ended
    keeps its final state until it is loaded again.

    :param settings: the env settings.
    :param n_rows: number of airspaces.
    """

    xp: Math = ArrayMath
    #: The rows whose aircraft fly at the start of a decision (None: every row). Here every row flies
    #: until it is loaded again; a multi-agent core keeps aircraft that have finished out of the air.
    flying: np.ndarray | None = None

    def __init__(self, settings: FreeFlightSettings, n_rows: int) -> None:
        self.settings = settings
        self.n_rows = n = n_rows
        self.rows = np.arange(n)
        self.traffic = RouteTraffic(n, settings.n_routes_range[1])
        self.distances = np.full((n, self.traffic.n_slots), FAR)  # ownship to each route slot, after the last step
        self.scenarios: list[sc.Scenario | None] = [None] * n
        self._m = settings.n_observed
        self._relative = settings.relative_positions
        self._knn = settings.observation == "knn"
        self._clock = 0
        self._speed_change, self._heading_change = SPEED_CHANGE, HEADING_CHANGE
        self._info = InfoBuilder(n, typical_goal_part(settings), settings.action_repeat, settings.progress_reward != 0.0)
        self._init_ownship()

    def _init_ownship(self) -> None:
        n = self.n_rows
        self.x, self.y, self.speed, self.heading = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
        self.cos, self.sin = np.ones(n), np.zeros(n)  # of the heading: the dynamics compute them, the observation reuses them
        self.goal_x, self.goal_y = np.zeros(n), np.zeros(n)
        self.goal_distance, self.intruder_distance = np.zeros(n), np.zeros(n)
        self.t = np.zeros(n, dtype=np.int64)  # env steps in the episode
        steps = self.settings.max_steps + 1  # one spare step: a row that has stopped may read it, harmlessly
        # The episode's noise, (row, step) flattened: one gather per step.
        self._speed_noise, self._heading_noise = np.zeros(n * steps), np.zeros(n * steps)
        self._noise_base = self.rows * steps

    # ------------------------------------------------------------------ scenarios
    def load(self, row: int, scenario: sc.Scenario) -> None:
        """Start ``row`` on ``scenario``."""
        self.scenarios[row] = scenario
        self._load_traffic(row, scenario)
        self.x[row], self.y[row] = scenario.ownship_position
        self.speed[row], self.heading[row] = scenario.ownship_speed, scenario.ownship_heading
        self.cos[row], self.sin[row] = np.cos(self.heading[row]), np.sin(self.heading[row])
        self.goal_x[row], self.goal_y[row] = scenario.goal
        self.t[row] = 0
        start = row * (self.settings.max_steps + 1)
        self._speed_noise[start : start + self.settings.max_steps] = scenario.noise[:, 0]
        self._heading_noise[start : start + self.settings.max_steps] = scenario.noise[:, 1]
        self.distances[row] = distances(self.x[row] + 1j * self.y[row], self.traffic.position[row])
        self.intruder_distance[row] = self.distances[row].min()
        self.goal_distance[row] = goal_distance(self.x[row], self.y[row], self.goal_x[row], self.goal_y[row])

    def _load_traffic(self, row: int, scenario: sc.Scenario) -> None:
        self.traffic.load(row, scenario.routes, scenario.intruder_position, scenario.intruder_velocity)
        if self.distances.shape[1] != self.traffic.n_slots:  # a scenario with more routes than any before
            extra = np.full((self.n_rows, self.traffic.n_slots - self.distances.shape[1]), FAR)
            self.distances = np.concatenate([self.distances, extra], axis=1)
        self._info.set_route_count(row, scenario.n_routes)

    def _noise_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        index = self._noise_base + t
        return self._speed_noise[index], self._heading_noise[index]

    # ------------------------------------------------------------------ dynamics
    def step(self, actions: np.ndarray) -> DecisionResult:
        """One decision of every row: ``actions`` (n_rows,) ints in 0..8, each repeated ``action_repeat`` env steps.

        Rewards and conflict steps are summed over the repeat; a row stops at a collision, at its
        goal or at the step limit, and flies no further env steps of this decision.
        """
        settings, xp = self.settings, self.xp
        speed_change, heading_change = self._speed_change[actions], self._heading_change[actions]
        totals = DecisionTotals(settings, self.n_rows, xp, self.flying)
        distance_before = self.goal_distance
        for _ in range(settings.action_repeat):
            active = totals.active
            self._fly(speed_change, heading_change, active)
            self._clock += 1
            nearest = self._move_others(active)
            self.goal_distance = goal_distance(self.x, self.y, self.goal_x, self.goal_y, xp)
            self._record_trail(active)
            flies_on = totals.add(classify(nearest, self.goal_distance, active, xp), self.t)
            if totals.active is not active:  # some rows stopped at this env step
                self._rows_stopped(active, totals.active)
            if not flies_on:
                break
        return totals.result(distance_before, self.goal_distance, self.t)

    def _rows_stopped(self, before: np.ndarray | None, after: np.ndarray) -> None:
        """Rows that flew this env step (``before``; None: all) and stopped at it (not in ``after``). A row's
        own traffic stops with it here, so its final state is simply its state after the decision."""

    def _move_others(self, active: np.ndarray | None) -> np.ndarray:
        """One env step of everything but the rows' own aircraft (the route traffic of every ``active`` row),
        then each row's distances to them; returns the distance to the nearest."""
        self.traffic.advance(self.t, self._clock, active)
        self.distances = distances(self.x + 1j * self.y, self.traffic.position, self.xp)
        self.intruder_distance = nearest = self.xp.row_min(self.distances)
        return nearest

    def _fly(self, speed_change: np.ndarray, heading_change: np.ndarray, active: np.ndarray | None) -> None:
        """One env step of the ownship of every ``active`` row (all when None)."""
        xp = self.xp
        speed_noise, heading_noise = self._noise_at(self.t)
        moved = advance_aircraft(
            self.x, self.y, self.speed, self.heading, speed_change, heading_change, speed_noise, heading_noise, xp
        )
        if active is None:
            self.x, self.y, self.speed, self.heading, self.cos, self.sin = moved
            self.t += 1
        else:
            old = (self.x, self.y, self.speed, self.heading, self.cos, self.sin)
            self.x, self.y, self.speed, self.heading, self.cos, self.sin = (
                xp.where(active, new, before) for new, before in zip(moved, old, strict=True)
            )
            self.t += active

    def _record_trail(self, active: np.ndarray | None) -> None:
        """Keep the positions of this env step (only the single env keeps a trail)."""

    # ------------------------------------------------------------------ observations and infos
    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Observations (len(rows), 4m + 8) float32 of every row, or of ``rows``."""
        index = self.rows if rows is None else rows
        m, traffic = self._m, self.traffic
        obs = np.empty((len(index), observation_size(m)), dtype=np.float32)
        if self._knn:
            counts = traffic.counts if rows is None else traffic.counts[index]
            near = self.distances if rows is None else self.distances[index]
            slots = nearest_slots(near, counts, m, may_pad=traffic.min_count < m)
            # Flat indices: cheaper than take_along_axis.
            flat = slots + (traffic.row_offsets if rows is None else traffic.row_offsets[index])
            positions = traffic.flat_position[flat]
            velocity = traffic.flat_velocity_features[flat]
        else:
            positions = traffic.position[index, :m]
            velocity = traffic.velocity_features[index, :m]
        origin = self._own_position(index) if self._relative else None
        write_others(obs[:, : 4 * m].reshape(len(index), m, 4), positions, velocity, origin, self.xp)
        self._write_own(obs[:, 4 * m :], index)
        return obs

    def _own_position(self, index: np.ndarray) -> np.ndarray:
        return self.x[index] + 1j * self.y[index]

    def _write_own(self, out: np.ndarray, index: np.ndarray) -> None:
        features = own_features(
            self.x[index], self.y[index], self.speed[index], self.heading[index], self.cos[index], self.sin[index],
            self.goal_x[index], self.goal_y[index], self._relative,
        )  # fmt: skip
        for column, feature in enumerate(features):
            out[:, column] = feature

    def infos(self, result: DecisionResult) -> list[dict[str, Any]]:
        """The info dict of every row after ``result``'s decision."""
        return self._info.build(result, self.t, self.goal_distance, self.intruder_distance)

    def reset_info(self, row: int) -> dict[str, Any]:
        """The info of ``row`` right after it was loaded."""
        return self._info.reset_info(
            float(self.goal_distance[row]), float(self.intruder_distance[row]), int(self.traffic.counts[row])
        )

    # ------------------------------------------------------------------ per-row state, for rendering and explanation
    def ownship_state(self, row: int) -> dict[str, float]:
        """The ownship's x, y (px), speed (px/step) and heading (radians)."""
        return {
            "x": float(self.x[row]),
            "y": float(self.y[row]),
            "speed": float(self.speed[row]),
            "heading": float(self.heading[row]),
        }

    def intruder_positions(self, row: int) -> np.ndarray:
        """(n, 2) intruder positions in px."""
        position = self.traffic.position[row, : self.traffic.counts[row]]
        return np.stack([position.real, position.imag], axis=1)

    def goal(self, row: int) -> np.ndarray:
        return np.array([self.goal_x[row], self.goal_y[row]])

    def ownship_steps(self, row: int) -> int:
        return int(self.t[row])


class SingleFlightCore(FreeFlightCore):
    """One FreeFlight airspace, its ownship held in Python floats: the same rules and step loop as
    :class:`FreeFlightCore`, without the cost of arrays of one element. It also keeps the ownship's trail.
    """

    xp = ScalarMath

    def __init__(self, settings: FreeFlightSettings) -> None:
        super().__init__(settings, 1)
        self._speed_change, self._heading_change = SPEED_CHANGE.tolist(), HEADING_CHANGE.tolist()
        #: The ownship's position after every env step of the episode, the start first.
        self.trail: list[tuple[float, float]] = []

    def _init_ownship(self) -> None:
        self.x = self.y = self.speed = self.heading = self.sin = self.goal_x = self.goal_y = 0.0
        self.cos = 1.0
        self.goal_distance = self.intruder_distance = 0.0
        self.t = 0
        self._noise_steps: list[list[float]] = []

    def load(self, row: int, scenario: sc.Scenario) -> None:
        xp = self.xp
        self.scenarios[0] = scenario
        self._load_traffic(0, scenario)
        self.x, self.y = float(scenario.ownship_position[0]), float(scenario.ownship_position[1])
        self.speed, self.heading = float(scenario.ownship_speed), float(scenario.ownship_heading)
        self.cos, self.sin = xp.cos(self.heading), xp.sin(self.heading)
        self.goal_x, self.goal_y = float(scenario.goal[0]), float(scenario.goal[1])
        self.t = 0
        self._noise_steps = scenario.noise.tolist()
        self.distances = distances(complex(self.x, self.y), self.traffic.position, xp)
        self.intruder_distance = xp.row_min(self.distances)
        self.goal_distance = goal_distance(self.x, self.y, self.goal_x, self.goal_y, xp)
        self.trail = [(self.x, self.y)]

    def _noise_at(self, t: int) -> tuple[float, float]:  # type: ignore[override]
        speed_noise, heading_noise = self._noise_steps[t]
        return speed_noise, heading_noise

    def _record_trail(self, active: Any) -> None:
        self.trail.append((self.x, self.y))

    def _own_position(self, index: np.ndarray) -> complex:  # type: ignore[override]
        return complex(self.x, self.y)

    def _write_own(self, out: np.ndarray, index: np.ndarray) -> None:
        out[0] = own_features(
            self.x, self.y, self.speed, self.heading, self.cos, self.sin, self.goal_x, self.goal_y, self._relative
        )

    def info(self, result: DecisionResult) -> dict[str, Any]:
        """The info dict after ``result``'s decision."""
        return self._info.build_one(result, self.t, self.goal_distance, self.intruder_distance)

    def reset_info(self, row: int = 0) -> dict[str, Any]:
        return self._info.reset_info(self.goal_distance, self.intruder_distance, int(self.traffic.counts[0]))

    def ownship_state(self, row: int = 0) -> dict[str, float]:
        return {"x": self.x, "y": self.y, "speed": self.speed, "heading": self.heading}

    def goal(self, row: int = 0) -> np.ndarray:
        return np.array([self.goal_x, self.goal_y])

    def ownship_steps(self, row: int = 0) -> int:
        return self.t
