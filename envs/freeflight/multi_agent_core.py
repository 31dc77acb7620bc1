"""The multi-agent FreeFlight core: ``n_airspaces`` airspaces, each with ``n_aircraft`` controlled
aircraft (one row each, airspace by airspace) and optional route traffic.

It is composed of the single-agent core's pieces, with the aircraft as its rows: the same decision
loop (:func:`~freeflight.core.play_decision`), aircraft state (:class:`~freeflight.aircraft.Fleet`),
route traffic, outcome and reward rules, observation writers and info builder. What it adds is who
the *others* are. Each aircraft's candidates are the other controlled aircraft of its
airspace (slots ``0 .. n_aircraft - 1``, its own slot and those of aircraft that are not in the
air at :data:`~freeflight.dynamics.FAR`) followed by the airspace's route intruders; the nearest of
them decides a collision or a conflict, so an NMAC between two controlled aircraft shows in both
their nearest distances, and the k nearest of them, controlled or not, fill its observation.

An aircraft that reaches its goal, collides or is truncated leaves the air at that env step
(:meth:`MultiAgentCore.land` makes it final); the envs decide whether it waits or respawns.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from freeflight import scenario as sc
from freeflight.aircraft import Fleet
from freeflight.backend import ArrayMath
from freeflight.core import play_decision
from freeflight.dynamics import FAR, HEADING_CHANGE, SPEED_CHANGE, RouteTraffic, distances, velocity_features
from freeflight.info import InfoBuilder
from freeflight.multi_agent_scenario import AirspaceScenario, Flight, MultiAgentSettings
from freeflight.observation import nearest_slots, observation_blocks, write_mask, write_others
from freeflight.rules import DecisionResult, typical_goal_part

#: An aircraft alone in its airspace (no other aircraft in the air, no routes) sees in every slot of
#: its observation a stationary phantom at the airspace corner farthest from it: at least 400 * sqrt(2)
#: (about 566) px away, beyond anything the rules react to, and inside the observation's bounds.
CORNERS = np.array([0.0, sc.AIRSPACE_SIZE, 1j * sc.AIRSPACE_SIZE, sc.AIRSPACE_SIZE + 1j * sc.AIRSPACE_SIZE])
#: The scaled velocity features of a stationary aircraft.
STILL = complex(velocity_features(np.zeros(2)))


class MultiAgentCore:
    """The state of ``n_airspaces`` multi-agent airspaces and the rules that step them.

    Row ``s * n_aircraft + i`` is aircraft ``i`` of airspace ``s``. Every airspace must be loaded
    (:meth:`load_airspace`) before the first :meth:`step`.

    :param settings: the multi-agent settings.
    :param n_airspaces: number of airspaces.
    :param keep_trails: keep every aircraft's positions (for rendering; costs a list append per env step).
    """

    def __init__(self, settings: MultiAgentSettings, n_airspaces: int, keep_trails: bool = False) -> None:
        self.settings = settings
        self.n_airspaces = n_airspaces
        self.n_aircraft = n = settings.n_aircraft
        self.n_rows = n_airspaces * n
        self.rows = np.arange(self.n_rows)
        self.aircraft = Fleet(self.n_rows, settings.max_steps)
        self.traffic = RouteTraffic(n_airspaces, settings.n_routes_range[1])
        self.airspace_of_row = np.repeat(np.arange(n_airspaces), n)
        #: Aircraft in the air: flying, or loaded and not yet flown; False once landed (goal, NMAC, truncation).
        self.alive = np.zeros(self.n_rows, dtype=bool)
        #: The aircraft that fly the next decision (None: every one), from :attr:`alive`.
        self.flying: np.ndarray | None = None
        #: Aircraft that were in the air at the last env step (whose positions the others' distances saw).
        self.present = np.zeros(self.n_rows, dtype=bool)
        self.airspace_t = np.zeros(n_airspaces, dtype=np.int64)  # env steps since the airspace was loaded
        #: The most controlled aircraft in one connected group of pairwise losses of separation, per
        #: airspace, since it was loaded (kept for the airspaces loaded with ``track_clusters``, else 0).
        self.largest_cluster = np.zeros(n_airspaces, dtype=np.int64)
        self.track_clusters = np.ones(n_airspaces, dtype=bool)
        self.airspace_scenarios: list[AirspaceScenario | None] = [None] * n_airspaces
        self.keep_trails = keep_trails
        self.trails: list[list[tuple[float, float]]] = [[] for _ in range(self.n_rows)]
        #: Each aircraft's distance to its candidates (the aircraft of its airspace, then its route slots),
        #: and to the nearest of them, after the last env step.
        self._candidates = n + self.traffic.n_slots
        self.distances = np.full((self.n_rows, self._candidates), FAR)
        self.intruder_distance = np.zeros(self.n_rows)
        self._final_observation = np.zeros((self.n_rows, settings.observation_size), dtype=np.float32)
        self._m = settings.n_observed
        self._relative = settings.relative_positions
        self._clock = 0
        self._info = InfoBuilder(
            self.n_rows, typical_goal_part(settings), settings.action_repeat, settings.progress_reward != 0.0
        )
        #: Whether every airspace's distances must be measured anew (they were reallocated for more route slots).
        self._remeasure_all = True
        self._update_flying()

    # ------------------------------------------------------------------ loading and landing
    def load_airspace(self, airspace: int, scenario: AirspaceScenario, track_clusters: bool = True) -> None:
        """Start ``airspace`` on ``scenario``: its route traffic and every one of its aircraft. Call
        :meth:`measure` before observing.

        :param track_clusters: keep its :attr:`largest_cluster` (a scenario played out reports it; continuous
            traffic, which reports none, skips the search).
        """
        if scenario.n_aircraft != self.n_aircraft:
            raise ValueError(f"the scenario has {scenario.n_aircraft} aircraft, the airspace {self.n_aircraft}")
        self.airspace_scenarios[airspace] = scenario
        self.traffic.load(airspace, scenario.routes, scenario.intruder_position, scenario.intruder_velocity)
        if self.traffic.n_slots + self.n_aircraft != self._candidates:  # more routes than any scenario before
            self._candidates = self.n_aircraft + self.traffic.n_slots
            self.distances = np.full((self.n_rows, self._candidates), FAR)
            self._remeasure_all = True
        self.airspace_t[airspace] = 0
        self.largest_cluster[airspace] = 0
        self.track_clusters[airspace] = track_clusters
        for i in range(self.n_aircraft):
            row = airspace * self.n_aircraft + i
            flight = Flight(scenario.start[i], scenario.goal[i], float(scenario.speed[i]), float(scenario.heading[i]),
                            scenario.noise[i])  # fmt: skip
            self._start_flight(row, flight)
            self._info.set_route_count(row, scenario.n_routes)

    def respawn(self, row: int, flight: Flight) -> None:
        """Start a new flight on ``row`` (its airspace and route traffic go on). Call :meth:`measure` before observing."""
        self._start_flight(row, flight)

    def _start_flight(self, row: int, flight: Flight) -> None:
        self.aircraft.start(row, flight.start, flight.speed, flight.heading, flight.goal, flight.noise)
        self.alive[row] = True
        if self.keep_trails:
            self.trails[row] = [(float(self.aircraft.x[row]), float(self.aircraft.y[row]))]
        self._update_flying()

    def land(self, rows: np.ndarray) -> None:
        """Take the aircraft of ``rows`` (indices or a mask) out of the air. Call :meth:`measure` before observing."""
        self.alive[rows] = False
        self._update_flying()

    def _update_flying(self) -> None:
        self.flying = None if self.alive.all() else self.alive.copy()

    def measure(self, airspaces: np.ndarray | None = None) -> None:
        """Distances between the aircraft in the air as they are now (after loads, landings and respawns).

        :param airspaces: the airspaces whose aircraft changed since the last env step (landed, respawned,
            loaded); None: every airspace. The others' distances are still those of the last env step.
        """
        if airspaces is None or self._remeasure_all:
            self._measure(self.alive)
            self.aircraft.measure_goal()
            return
        self._measure(self.alive, airspaces)
        self.aircraft.measure_goal(self._rows_of(airspaces))
        waiting = np.flatnonzero(np.logical_not(self.alive))
        if len(waiting):
            # An aircraft out of the air kept the distance of its last env step while the others flew; measured
            # now, it is to the others in the air as they are (its distances are this env step's: it is still).
            self.intruder_distance[waiting] = ArrayMath.row_min(self.distances[waiting])

    def _rows_of(self, airspaces: np.ndarray) -> np.ndarray:
        """The rows of ``airspaces``, airspace by airspace."""
        return (airspaces[:, None] * self.n_aircraft + np.arange(self.n_aircraft)).reshape(-1)

    def airspace_alive(self) -> np.ndarray:
        """(n_airspaces,) how many aircraft of each airspace are in the air."""
        return self.alive.reshape(self.n_airspaces, self.n_aircraft).sum(axis=1)

    # ------------------------------------------------------------------ the decision
    def step(self, actions: np.ndarray) -> DecisionResult:
        """One decision of every aircraft in the air: ``actions`` (n_rows,) ints in 0..8 (a landed aircraft's is
        ignored; see :func:`~freeflight.core.play_decision`)."""
        return play_decision(
            self.settings, self.aircraft, self._move_others, SPEED_CHANGE[actions], HEADING_CHANGE[actions],
            self.flying, self._rows_stopped,
        )  # fmt: skip

    def _move_others(self, active: np.ndarray | None) -> np.ndarray:
        """One env step of the route traffic of every airspace with an ``active`` aircraft, then each aircraft's
        distances to the others in the air; returns the distance to the nearest."""
        self._clock += 1
        airspaces_active = None if active is None else np.any(active.reshape(self.n_airspaces, self.n_aircraft), axis=1)
        self.airspace_t += 1 if airspaces_active is None else airspaces_active
        if self.traffic.n_slots:
            self.traffic.advance(self.airspace_t, self._clock, airspaces_active)
        if active is None:
            nearest = self._measure(self.alive)
        else:
            before = self.intruder_distance
            nearest = self._measure(active)
            # A row that stopped earlier in this decision (a collision at its third of five env steps, say) keeps
            # the distance of its last env step, as a single env's row does: the others flying on in its
            # airspace, or nobody (a sentinel 1e9 px), are not what its info reports.
            self.intruder_distance = np.where(active, nearest, before)
        if self.keep_trails:
            x, y = self.aircraft.x, self.aircraft.y
            for row in np.flatnonzero(self.alive if active is None else active).tolist():
                self.trails[row].append((float(x[row]), float(y[row])))
        return nearest

    def _measure(self, present: np.ndarray, airspaces: np.ndarray | None = None) -> np.ndarray:
        """Each aircraft's distances to its candidates, with the aircraft not ``present`` out of the air; of the
        aircraft of ``airspaces`` only (None: of every airspace). Returns the distances to the nearest."""
        n, c = self.n_aircraft, self._candidates
        own = self.aircraft.x + 1j * self.aircraft.y
        if airspaces is None:
            self._remeasure_all = False
            self.present = present.copy()
            grid = self.distances.reshape(self.n_airspaces, n, c)
            self._fill(grid, own.reshape(-1, n), present.reshape(-1, n), self.traffic.position)
            self.intruder_distance = nearest = ArrayMath.row_min(self.distances)
            if self.track_clusters.all():
                self._track_clusters(grid[:, :, :n], self.present.reshape(-1, n), np.arange(self.n_airspaces))
            elif self.track_clusters.any():
                tracked = np.flatnonzero(self.track_clusters)
                self._track_clusters(grid[tracked, :, :n], self.present.reshape(-1, n)[tracked], tracked)
            return nearest
        rows = self._rows_of(airspaces)
        self.present = self.present.copy()
        self.present[rows] = present[rows]
        grid = np.empty((len(airspaces), n, c))
        self._fill(grid, own[rows].reshape(-1, n), present[rows].reshape(-1, n), self.traffic.position[airspaces])
        self.distances.reshape(self.n_airspaces, n, c)[airspaces] = grid
        nearest = ArrayMath.row_min(grid.reshape(-1, c))
        self.intruder_distance = self.intruder_distance.copy()
        self.intruder_distance[rows] = nearest
        tracked = self.track_clusters[airspaces]
        if tracked.any():
            self._track_clusters(grid[tracked, :, :n], present[rows].reshape(-1, n)[tracked], airspaces[tracked])
        return self.intruder_distance

    def _fill(self, grid: np.ndarray, own: np.ndarray, present: np.ndarray, intruders: np.ndarray) -> None:
        """Distances ``grid`` (a, n, candidates) of airspaces whose aircraft are at ``own`` (a, n) complex, those
        ``present`` in the air, with the route intruders at ``intruders`` (a, slots) complex."""
        a, n, c = grid.shape
        in_air = np.where(present, own, FAR)
        # From each aircraft's true position (an aircraft that has just landed sees the others from
        # where it stopped: its final observation) to every aircraft in the air.
        np.abs(own[:, :, None] - in_air[:, None, :], out=grid[:, :, :n])
        grid.reshape(a, n * c)[:, np.arange(n) * (c + 1)] = FAR  # oneself
        if c > n:
            grid[:, :, n:] = distances(own, intruders[:, None, :])

    def _track_clusters(self, between: np.ndarray, present: np.ndarray, airspaces: np.ndarray) -> None:
        """Keep the largest conflict cluster of each of ``airspaces``: controlled aircraft joined by pairwise
        losses of separation, directly or through each other. ``between`` (a, n, n) holds the distances between
        their aircraft, FAR to an aircraft out of the air; ``present`` (a, n) the aircraft in the air.

        A cluster is at most as large as the number of aircraft in conflict with another, so only airspaces in
        which that number exceeds the largest cluster so far are searched: there, the connected components of
        the graph of the aircraft in conflict (repeated squaring of its reachability, until it stops growing).
        """
        near = between < sc.CONFLICT_DISTANCE
        involved = near.any(axis=2) & present
        counts = np.count_nonzero(involved, axis=1)
        grow = np.flatnonzero(counts > self.largest_cluster[airspaces])
        if not len(grow):
            return
        size = int(counts[grow].max())
        # Each airspace's aircraft in conflict first (in aircraft order), padded to ``size`` with others, masked.
        members = np.argsort(~involved[grow], axis=1, kind="stable")[:, :size]
        valid = np.arange(size) < counts[grow][:, None]
        linked = near[grow[:, None, None], members[:, :, None], members[:, None, :]]
        linked &= valid[:, :, None] & valid[:, None, :]
        reach = linked | np.eye(size, dtype=bool)
        for _ in range(max(1, int(np.ceil(np.log2(size))))):
            wider = (reach.astype(np.float32) @ reach.astype(np.float32)) > 0
            if np.array_equal(wider, reach):
                break
            reach = wider
        sizes = np.count_nonzero(reach, axis=2).max(axis=1)
        index = airspaces[grow]
        self.largest_cluster[index] = np.maximum(self.largest_cluster[index], sizes)

    def _rows_stopped(self, before: np.ndarray | None, after: np.ndarray) -> None:
        # The others fly on after an aircraft stops (the rest of the decision's env steps), and it is then
        # out of the air: what it saw at its last env step is its final observation.
        stopped = np.flatnonzero(np.logical_not(after) if before is None else before & np.logical_not(after))
        self._final_observation[stopped] = self.observe(stopped)

    def final_observations(self, rows: np.ndarray) -> np.ndarray:
        """What the aircraft of ``rows``, which stopped in the last decision, saw at their last env step."""
        return self._final_observation[rows].copy()

    # ------------------------------------------------------------------ observations and infos
    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Observations (len(rows), 4k + 8) float32 (5k + 8 with the neighbour mask) of every aircraft, or of
        ``rows``: the k nearest of the aircraft in the air at the last env step (and the route intruders),
        controlled or not; the mask is 1 for each slot that shows one of them, 0 for padding."""
        index = self.rows if rows is None else np.asarray(rows)
        s, n, k = self.n_airspaces, self.n_aircraft, self._m
        aircraft = self.aircraft
        airspace = self.airspace_of_row[index]
        others = self.present.reshape(s, n).sum(axis=1)[airspace] - self.present[index] + self.traffic.counts[airspace]
        alone = others == 0
        near = self.distances if rows is None else self.distances[index]
        slots = nearest_slots(near, np.maximum(others, 1), k, may_pad=bool((others < k).any()))
        flat = slots + (airspace * self._candidates)[:, None]
        velocity = velocity_features(np.stack([aircraft.speed * aircraft.cos, aircraft.speed * aircraft.sin], axis=-1))
        own = aircraft.x + 1j * aircraft.y
        positions = np.concatenate([own.reshape(s, n), self.traffic.position], axis=1).reshape(-1)[flat]
        velocities = np.concatenate([velocity.reshape(s, n), self.traffic.velocity_features], axis=1).reshape(-1)[flat]
        if alone.any():
            lonely = own[index[alone]]
            farthest = CORNERS[np.abs(CORNERS[None, :] - lonely[:, None]).argmax(axis=1)]
            positions[alone] = farthest[:, None]
            velocities[alone] = STILL
        obs = np.empty((len(index), self.settings.observation_size), dtype=np.float32)
        others_block, mask, own_block = observation_blocks(obs, k, self.settings.neighbour_mask)
        origin = own[index] if self._relative else None
        write_others(others_block, positions, velocities, origin)
        if mask is not None:
            write_mask(mask, others)
        aircraft.write_features(own_block, slice(None) if rows is None else index, self._relative)
        return obs

    def infos(self, result: DecisionResult) -> list[dict[str, Any]]:
        """The info dict of every row after ``result``'s decision."""
        return self._info.build(result, self.aircraft.t, self.aircraft.goal_distance, self.intruder_distance)

    def reset_info(self, row: int) -> dict[str, Any]:
        """The info of ``row`` right after its flight started (and :meth:`measure`)."""
        return self._info.reset_info(
            float(self.aircraft.goal_distance[row]), float(self.intruder_distance[row]),
            int(self.traffic.counts[self.airspace_of_row[row]]),
        )  # fmt: skip

    # ------------------------------------------------------------------ per-aircraft and per-airspace state
    def ownship_state(self, row: int) -> dict[str, float]:
        """Row ``row``'s aircraft: x, y (px), speed (px/step) and heading (radians)."""
        return self.aircraft.state(row)

    def goal(self, row: int) -> np.ndarray:
        """Row ``row``'s goal (2,) px."""
        return self.aircraft.goal(row)

    def ownship_steps(self, row: int) -> int:
        """Env steps of row ``row``'s current flight."""
        return int(self.aircraft.t[row])

    def aircraft_positions(self, airspace: int) -> np.ndarray:
        """(n, 2) positions of ``airspace``'s controlled aircraft in px (landed ones where they stopped)."""
        return self.aircraft.positions(slice(airspace * self.n_aircraft, (airspace + 1) * self.n_aircraft))

    def intruder_positions(self, airspace: int) -> np.ndarray:
        """(r, 2) positions of ``airspace``'s route intruders in px."""
        return self.traffic.positions(airspace)

    def describe(self, row: int) -> dict[str, Any]:
        """Row ``row``'s aircraft: its state, goal, env steps and whether it is in the air."""
        state = self.ownship_state(row)
        return {**state, "goal": self.goal(row), "steps": self.ownship_steps(row), "alive": bool(self.alive[row])}
