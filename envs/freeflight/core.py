"""The FreeFlight core: the one decision loop, and the airspaces of one controlled aircraft (the ownship)
among route traffic that it plays.

:func:`play_decision` plays one decision (``action_repeat`` env steps) of any controlled aircraft
(:mod:`freeflight.aircraft`) among any others, by the rules: the dynamics (:mod:`freeflight.dynamics`),
the outcome and reward rules and their sums over the repeat (:mod:`freeflight.rules`).
:class:`FreeFlightCore` holds ``n_rows`` airspaces in arrays (:class:`~freeflight.FreeFlightVecEnv`);
:class:`SingleFlightCore` holds one, its ownship in Python floats (:class:`~freeflight.FreeFlightEnv`).
Both are composed of the same pieces: the aircraft, the route traffic, the observation writers
(:mod:`freeflight.observation`), the info schema (:mod:`freeflight.info`) and the scenario drawing
(:func:`draw_scenario`); the multi-agent core (:mod:`freeflight.multi_agent_core`) composes them too.
The random generators stay with the envs: a core is told which scenario each row plays.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from freeflight import scenario as sc
from freeflight.aircraft import HEADING_CHANGES, SPEED_CHANGES, Fleet, Ownship
from freeflight.backend import ArrayMath, ScalarMath
from freeflight.dynamics import FAR, HEADING_CHANGE, SPEED_CHANGE, RouteTraffic, distances
from freeflight.info import InfoBuilder
from freeflight.observation import (
    mask_of_one,
    nearest_of_one,
    nearest_slots,
    observation_blocks,
    others_of_one,
    write_mask,
    write_others,
)
from freeflight.rules import DecisionResult, DecisionTotals, classify, goal_distance, typical_goal_part
from freeflight.settings import FreeFlightSettings

#: One env step of everything but the controlled aircraft: given the aircraft flying it (None: all), it
#: moves the others and returns each aircraft's distance (px) to its nearest other.
MoveOthers = Callable[[Any], Any]
#: Told which aircraft flew an env step (None: all) and which of them fly on, when some stopped at it.
OnStop = Callable[[Any, Any], None]


def draw_scenario(settings: FreeFlightSettings, rng: np.random.Generator, options: dict[str, Any] | None) -> sc.Scenario:
    """What ``reset(options=...)`` draws from an env's generator: the route count, the scenario, then any hand placement."""
    return sc.draw_episode(
        rng, settings.n_routes_range, options, settings.catalogue, settings.random_routes, settings.max_steps,
        settings.noise, fixed_count=settings.fixed_route_count,
    )  # fmt: skip


def play_decision(
    settings: FreeFlightSettings,
    aircraft: Fleet | Ownship,
    move_others: MoveOthers,
    speed_change: Any,
    heading_change: Any,
    flying: np.ndarray | None = None,
    on_stop: OnStop | None = None,
) -> DecisionResult:
    """One decision of the controlled ``aircraft``: each action's change, repeated ``action_repeat`` env steps.

    Every env step flies the aircraft still flying, then the others (``move_others``), and scores the
    step from the distances. Rewards and conflict steps are summed over the repeat; an aircraft stops at
    a collision, at its goal or at the step limit, and flies no further env steps of this decision.

    :param settings: the env settings.
    :param aircraft: the controlled aircraft (their ``xp`` is the math the rules run in).
    :param move_others: one env step of everything else (see :data:`MoveOthers`).
    :param speed_change: each aircraft's speed change (px/step), from its action.
    :param heading_change: each aircraft's heading change (radians).
    :param flying: the aircraft that fly this decision (None: all); the others fly no env step.
    :param on_stop: called at an env step at which some aircraft stopped (see :data:`OnStop`).
    """
    xp = aircraft.xp
    totals = DecisionTotals(settings, aircraft.n, xp, flying)
    distance_before = aircraft.goal_distance
    for _ in range(settings.action_repeat):
        active = totals.active
        aircraft.fly(speed_change, heading_change, active)
        nearest = move_others(active)
        flies_on = totals.add(classify(nearest, aircraft.goal_distance, active, xp), aircraft.t)
        if on_stop is not None and totals.active is not active:
            on_stop(active, totals.active)
        if not flies_on:
            break
    return totals.result(distance_before, aircraft.goal_distance, aircraft.t)


class FreeFlightCore:
    """``n_rows`` FreeFlight airspaces, each one ownship among route traffic, in arrays, and the rules that step them.

    Every row must be loaded (:meth:`load`) before the first :meth:`step`. A row whose episode ended
    keeps its final state until it is loaded again: its traffic stops with it, so what it sees after
    the decision is its final observation.

    :param settings: the env settings.
    :param n_rows: number of airspaces.
    """

    def __init__(self, settings: FreeFlightSettings, n_rows: int) -> None:
        self.settings = settings
        self.n_rows = n = n_rows
        self.rows = np.arange(n)
        self.aircraft = Fleet(n, settings.max_steps)
        self.traffic = RouteTraffic(n, settings.n_routes_range[1])
        #: Each ownship's distance to each route slot, and to the nearest intruder, after the last env step.
        self.distances = np.full((n, self.traffic.n_slots), FAR)
        self.intruder_distance = np.zeros(n)
        self.scenarios: list[sc.Scenario | None] = [None] * n
        self._m = settings.n_observed
        self._relative = settings.relative_positions
        self._knn = settings.observation == "knn"
        self._clock = 0
        self._info = InfoBuilder(n, typical_goal_part(settings), settings.action_repeat, settings.progress_reward != 0.0)

    def load(self, row: int, scenario: sc.Scenario) -> None:
        """Start ``row`` on ``scenario``."""
        self.scenarios[row] = scenario
        traffic, aircraft = self.traffic, self.aircraft
        traffic.load(row, scenario.routes, scenario.intruder_position, scenario.intruder_velocity)
        if self.distances.shape[1] != traffic.n_slots:  # a scenario with more routes than any before
            extra = np.full((self.n_rows, traffic.n_slots - self.distances.shape[1]), FAR)
            self.distances = np.concatenate([self.distances, extra], axis=1)
        self._info.set_route_count(row, scenario.n_routes)
        aircraft.start(row, scenario.ownship_position, scenario.ownship_speed, scenario.ownship_heading, scenario.goal,
                       scenario.noise)  # fmt: skip
        self.distances[row] = distances(aircraft.x[row] + 1j * aircraft.y[row], traffic.position[row])
        self.intruder_distance[row] = self.distances[row].min()
        x, y = aircraft.x[row], aircraft.y[row]
        aircraft.goal_distance[row] = goal_distance(x, y, aircraft.goal_x[row], aircraft.goal_y[row])

    def step(self, actions: np.ndarray) -> DecisionResult:
        """One decision of every row: ``actions`` (n_rows,) ints in 0..8 (see :func:`play_decision`)."""
        return play_decision(self.settings, self.aircraft, self._move_traffic, SPEED_CHANGE[actions], HEADING_CHANGE[actions])

    def _move_traffic(self, active: np.ndarray | None) -> np.ndarray:
        """One env step of the route traffic of every ``active`` row; returns each ownship's nearest distance."""
        self._clock += 1
        aircraft = self.aircraft
        self.traffic.advance(aircraft.t, self._clock, active)
        self.distances = distances(aircraft.x + 1j * aircraft.y, self.traffic.position)
        self.intruder_distance = nearest = ArrayMath.row_min(self.distances)
        return nearest

    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Observations (len(rows), 4m + 8) float32 (5m + 8 with the neighbour mask) of every row, or of ``rows``."""
        index = self.rows if rows is None else rows
        m, traffic, aircraft = self._m, self.traffic, self.aircraft
        obs = np.empty((len(index), self.settings.observation_size), dtype=np.float32)
        others, mask, own = observation_blocks(obs, m, self.settings.neighbour_mask)
        counts = traffic.counts if rows is None else traffic.counts[index]
        if self._knn:
            near = self.distances if rows is None else self.distances[index]
            slots = nearest_slots(near, counts, m, may_pad=traffic.min_count < m)
            # Flat indices: cheaper than take_along_axis.
            flat = slots + (traffic.row_offsets if rows is None else traffic.row_offsets[index])
            positions = traffic.flat_position[flat]
            velocity = traffic.flat_velocity_features[flat]
        else:
            positions = traffic.position[index, :m]
            velocity = traffic.velocity_features[index, :m]
        origin = aircraft.x[index] + 1j * aircraft.y[index] if self._relative else None
        write_others(others, positions, velocity, origin)
        if mask is not None:
            write_mask(mask, counts)
        aircraft.write_features(own, slice(None) if rows is None else index, self._relative)
        return obs

    def infos(self, result: DecisionResult) -> list[dict[str, Any]]:
        """The info dict of every row after ``result``'s decision."""
        aircraft = self.aircraft
        return self._info.build(result, aircraft.t, aircraft.goal_distance, self.intruder_distance)

    def reset_info(self, row: int) -> dict[str, Any]:
        """The info of ``row`` right after it was loaded."""
        return self._info.reset_info(
            float(self.aircraft.goal_distance[row]), float(self.intruder_distance[row]), int(self.traffic.counts[row])
        )

    # ------------------------------------------------------------------ per-row state, for rendering and explanation
    def ownship_state(self, row: int) -> dict[str, float]:
        """Row ``row``'s ownship: x, y (px), speed (px/step) and heading (radians)."""
        return self.aircraft.state(row)

    def intruder_positions(self, row: int) -> np.ndarray:
        """(n, 2) positions (px) of row ``row``'s route intruders."""
        return self.traffic.positions(row)

    def goal(self, row: int) -> np.ndarray:
        return self.aircraft.goal(row)

    def ownship_steps(self, row: int) -> int:
        return int(self.aircraft.t[row])


class SingleFlightCore:
    """One FreeFlight airspace, its ownship held in Python floats: the decision loop, rules and observation
    layout of :class:`FreeFlightCore`, without the cost of arrays of one element (the observation is
    assembled in Python floats, :func:`~freeflight.observation.others_of_one`). It also keeps the
    ownship's trail.

    :param settings: the env settings.
    """

    def __init__(self, settings: FreeFlightSettings) -> None:
        self.settings = settings
        self.aircraft = Ownship(settings.max_steps)
        self.traffic = RouteTraffic(1, settings.n_routes_range[1])
        self.scenario: sc.Scenario | None = None
        #: The ownship's position after every env step of the episode, the start first.
        self.trail: list[tuple[float, float]] = []
        #: The distance (px) to each route slot, and to the nearest intruder, after the last env step.
        self.distances: list[float] = []
        self.intruder_distance = 0.0
        self._m = settings.n_observed
        self._relative = settings.relative_positions
        self._knn = settings.observation == "knn"
        self._mask = settings.neighbour_mask
        self._clock = 0
        self._info = InfoBuilder(1, typical_goal_part(settings), settings.action_repeat, settings.progress_reward != 0.0)
        self._velocity: list[complex] = []
        self._count = 0
        self._row_view()

    def __getstate__(self) -> dict[str, Any]:
        return {key: value for key, value in self.__dict__.items() if key != "_positions"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)  # the row view is rebuilt, as RouteTraffic rebuilds its own
        self._row_view()

    def _row_view(self) -> None:
        # The traffic's one row: RouteTraffic moves its intruders in place, and replaces its arrays only
        # when a scenario needs more route slots (at a load).
        self._positions = self.traffic.position[0]

    def load(self, scenario: sc.Scenario) -> None:
        """Start on ``scenario``."""
        self.scenario = scenario
        traffic = self.traffic
        traffic.load(0, scenario.routes, scenario.intruder_position, scenario.intruder_velocity)
        self._row_view()
        self._velocity = traffic.velocity_features[0].tolist()  # constant through the episode
        self._count = int(traffic.counts[0])
        self._info.set_route_count(0, scenario.n_routes)
        own = self.aircraft
        own.start(scenario.ownship_position, scenario.ownship_speed, scenario.ownship_heading, scenario.goal, scenario.noise)
        self._measure()
        self.trail = [(own.x, own.y)]

    def step(self, action: int) -> DecisionResult:
        """One decision: ``action`` an int in 0..8 (see :func:`play_decision`)."""
        return play_decision(self.settings, self.aircraft, self._move_traffic, SPEED_CHANGES[action], HEADING_CHANGES[action])

    def _move_traffic(self, active: Any) -> float:
        own = self.aircraft
        self._clock += 1
        self.traffic.advance(own.t, self._clock)
        self.trail.append((own.x, own.y))
        return self._measure()

    def _measure(self) -> float:
        own = self.aircraft
        # Python's min over a list of a few dozen is much cheaper than NumPy's reduction; the list also
        # feeds the observation.
        self.distances = distances(complex(own.x, own.y), self._positions, ScalarMath).tolist()
        self.intruder_distance = nearest = min(self.distances)
        return nearest

    def observe(self) -> np.ndarray:
        """The observation (4m + 8,) float32, or (5m + 8,) with the neighbour mask."""
        own, m = self.aircraft, self._m
        slots = nearest_of_one(self.distances, self._count, m) if self._knn else range(m)
        origin = complex(own.x, own.y) if self._relative else None
        values = others_of_one(self._positions.tolist(), self._velocity, slots, origin)
        if self._mask:
            values += mask_of_one(self._count, m)
        values += own.features(self._relative)
        return np.array(values, dtype=np.float32)

    def info(self, result: DecisionResult) -> dict[str, Any]:
        """The info dict after ``result``'s decision."""
        own = self.aircraft
        return self._info.build_one(result, own.t, own.goal_distance, self.intruder_distance)

    def reset_info(self) -> dict[str, Any]:
        """The info right after a load."""
        own = self.aircraft
        return self._info.reset_info(own.goal_distance, self.intruder_distance, self._count)

    def intruder_positions(self) -> np.ndarray:
        """(n, 2) intruder positions in px."""
        return self.traffic.positions(0)
