"""Multi-agent FreeFlight's settings and scenarios: several controlled aircraft in one airspace, with
optional route traffic, drawn with the single env's pieces (:mod:`freeflight.scenario`).

A flight is drawn as a route is (:func:`freeflight.scenario.generate_routes`): its start on one side
of the [50, 750]^2 square, its goal on another side, at least 300 px apart. The aircraft starts at
a uniform speed, heading straight for its goal. Starts keep :data:`~freeflight.scenario.MIN_START_SEPARATION`
(37 px) from the aircraft already there, as route intruders keep it from the single env's ownship; the
boundary holds at most :data:`~freeflight.boundary.MAX_AIRCRAFT` (72) such starts (:mod:`freeflight.boundary`).

Seeds: ``reset(seed=a)`` of the PettingZoo env plays *airspace scenario* ``a``. Evaluation counts
flights, so the VecEnv's scenario queue takes *flight seeds*: flight ``f`` is aircraft
``f % n_aircraft`` of airspace scenario ``f // n_aircraft`` (:func:`flight_seed`, :func:`multi_agent_flights`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from freeflight import boundary
from freeflight import scenario as sc
from freeflight.checks import checked_array, checked_int
from freeflight.scenario import NRoutes
from freeflight.settings import FreeFlightSettings

#: Reset options of a multi-agent scenario: the route count and the hand placement of the aircraft.
MULTI_AGENT_OPTIONS = ("n_routes", "starts", "goals", "speeds", "headings")


@dataclass(frozen=True)
class MultiAgentSettings(FreeFlightSettings):
    """The settings of a multi-agent FreeFlight env: :class:`~freeflight.FreeFlightSettings` (the same
    dynamics, rewards and observation) plus the number of controlled aircraft.

    ``n_routes`` counts the non-cooperative route intruders, 0 (the default) for none. The
    observation must be ``"knn"``: the k nearest other aircraft, controlled or not. ``n_aircraft`` is at
    most :data:`~freeflight.boundary.MAX_AIRCRAFT` (72), the starts the boundary holds 37 px apart.
    """

    n_routes: NRoutes = 0
    n_aircraft: int = 10

    MIN_ROUTES: ClassVar[int] = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        n = checked_int("n_aircraft", self.n_aircraft, minimum=1)
        if n > boundary.MAX_AIRCRAFT:
            raise ValueError(
                f"n_aircraft must be at most {boundary.MAX_AIRCRAFT}, the starts 37 px apart that the boundary of the "
                f"[50, 750]^2 square holds (18 to each 700 px side); got {n}"
            )
        object.__setattr__(self, "n_aircraft", n)
        if self.observation != "knn":
            raise ValueError(
                f"a multi-agent env observes the k nearest other aircraft: observation must be 'knn', got {self.observation!r}"
            )


@dataclass
class AirspaceScenario:
    """One airspace's starting state and noise. Arrays are float64, positions in px."""

    routes: np.ndarray  # (r, 2, 2)
    intruder_position: np.ndarray  # (r, 2)
    intruder_velocity: np.ndarray  # (r, 2)
    start: np.ndarray  # (n, 2) the controlled aircraft's starts
    goal: np.ndarray  # (n, 2)
    speed: np.ndarray  # (n,)
    heading: np.ndarray  # (n,)
    noise: np.ndarray  # (n, max_steps, 2): speed and heading noise of each aircraft's env steps

    @property
    def n_routes(self) -> int:
        return len(self.routes)

    @property
    def n_aircraft(self) -> int:
        return len(self.start)


@dataclass
class Flight:
    """One controlled aircraft's start, goal, speed, heading and noise (what a respawn draws)."""

    start: np.ndarray  # (2,)
    goal: np.ndarray  # (2,)
    speed: float
    heading: float
    noise: np.ndarray  # (max_steps, 2)


def heading_to(start: np.ndarray, goal: np.ndarray) -> np.ndarray | float:
    """The heading (radians in [0, 2 pi)) from ``start`` straight at ``goal``."""
    delta = np.asarray(goal, dtype=np.float64) - np.asarray(start, dtype=np.float64)
    return np.mod(np.arctan2(delta[..., 1], delta[..., 0]), 2 * math.pi)


class BoundaryFull(Exception):
    """No part of the boundary is 37 px clear of the aircraft already there."""


def draw_flight(
    rng: np.random.Generator, avoid: np.ndarray, max_steps: int, noise_scale: float, when_full: str = "farthest"
) -> Flight:
    """Draw one flight: a start and goal as a route is drawn, redrawn (up to 100 times) while the start is
    within :data:`~freeflight.scenario.MIN_START_SEPARATION` of a position in ``avoid`` (m, 2); a uniform
    speed; and the noise of every env step. The order of the draws is part of the seeding contract.

    Where 100 draws find no clear start, the start is drawn uniformly from the part of the boundary that is
    clear (:func:`freeflight.boundary.free_point`) and its goal anew. Where no part is clear, ``when_full``
    decides: ``"farthest"`` starts at the boundary point farthest from everyone (a respawn into crowded
    traffic), ``"raise"`` raises :class:`BoundaryFull`.
    """
    clear = len(avoid) == 0
    avoid_x, avoid_y = avoid[:, 0].copy(), avoid[:, 1].copy()
    for _ in range(100):
        start, goal = sc.generate_routes(rng, 1)[0]
        if clear or np.hypot(avoid_x - start[0], avoid_y - start[1]).min() >= sc.MIN_START_SEPARATION:
            clear = True
            break
    if not clear:
        found = boundary.free_point(rng, avoid)
        if found is None and when_full == "raise":
            raise BoundaryFull
        side, start = boundary.farthest_point(avoid) if found is None else found
        goal = boundary.goal_for(rng, side, start)
    speed = float(rng.uniform(sc.MIN_SPEED, sc.MAX_SPEED))
    noise = sc.draw_noise(rng, max_steps, noise_scale)
    return Flight(start, goal, speed, float(heading_to(start, goal)), noise)


def _lattice_flights(rng: np.random.Generator, n: int, max_steps: int, noise_scale: float) -> list[Flight]:
    """``n`` flights from distinct points of :data:`freeflight.boundary.START_LATTICE`, which any count up to
    its 72 points takes 37 px apart."""
    flights = []
    for index in rng.choice(len(boundary.START_LATTICE), size=n, replace=False).tolist():
        start = boundary.START_LATTICE[index].copy()
        goal = boundary.goal_for(rng, int(boundary.LATTICE_SIDES[index]), start)
        speed = float(rng.uniform(sc.MIN_SPEED, sc.MAX_SPEED))
        flights.append(Flight(start, goal, speed, float(heading_to(start, goal)), sc.draw_noise(rng, max_steps, noise_scale)))
    return flights


def draw_airspace_scenario(
    settings: MultiAgentSettings, rng: np.random.Generator, options: dict[str, Any] | None = None
) -> AirspaceScenario:
    """What ``reset(options=...)`` draws from an airspace's generator: the route count, the routes,
    each aircraft's flight in turn (each start kept clear of the earlier ones; should the random starts
    leave no room, every flight anew from :data:`freeflight.boundary.START_LATTICE`), the intruders'
    starting points (kept clear of every start), then any hand placement.
    """
    options = check_multi_agent_options(options)
    if "n_routes" in options:
        low, high = sc.validate_n_routes(options["n_routes"], "options['n_routes']", minimum=settings.MIN_ROUTES)
    else:
        low, high = settings.n_routes_range
    n_routes = int(rng.integers(low, high + 1)) if low != high else low
    routes = sc.generate_routes(rng, n_routes) if settings.random_routes else settings.catalogue[:n_routes].copy()
    n = settings.n_aircraft
    flights: list[Flight] = []
    try:
        for _ in range(n):
            avoid = np.array([f.start for f in flights]).reshape(-1, 2)
            flights.append(draw_flight(rng, avoid, settings.max_steps, settings.noise, when_full="raise"))
    except BoundaryFull:  # the random starts jammed the boundary (possible above 32 aircraft): start again on the lattice
        flights = _lattice_flights(rng, n, settings.max_steps, settings.noise)
    start = np.array([f.start for f in flights])
    velocity = sc.route_velocities(routes)
    scenario = AirspaceScenario(
        routes=routes,
        intruder_position=sc.place_intruders(rng, routes, velocity, start),
        intruder_velocity=velocity,
        start=start,
        goal=np.array([f.goal for f in flights]),
        speed=np.array([f.speed for f in flights]),
        heading=np.array([f.heading for f in flights]),
        noise=np.stack([f.noise for f in flights]),
    )
    return place_aircraft(scenario, options)


def place_aircraft(scenario: AirspaceScenario, options: dict[str, Any]) -> AirspaceScenario:
    """Overwrite the drawn aircraft with hand-placed ``starts`` (n, 2), ``goals`` (n, 2), ``speeds`` (n,)
    and ``headings`` (n,, radians counter-clockwise from +x). Placed starts or goals without
    ``headings`` point every aircraft straight at its goal."""
    n = scenario.n_aircraft
    for key, attribute, shape in (("starts", "start", (n, 2)), ("goals", "goal", (n, 2))):
        if key in options:
            value = _array(options[key], key, shape)
            if np.any(value < 0) or np.any(value > sc.AIRSPACE_SIZE):
                raise ValueError(
                    f"options[{key!r}] must lie inside the airspace [0, {sc.AIRSPACE_SIZE:g}]^2, got {value.tolist()}"
                )
            setattr(scenario, attribute, value)
    if "starts" in options or "goals" in options:
        scenario.heading = np.asarray(heading_to(scenario.start, scenario.goal), dtype=np.float64).reshape(n)
    if "speeds" in options:
        speed = _array(options["speeds"], "speeds", (n,))
        if np.any(speed < sc.MIN_SPEED) or np.any(speed > sc.MAX_SPEED):
            raise ValueError(
                f"options['speeds'] must lie in [{sc.MIN_SPEED:.4f}, {sc.MAX_SPEED:.4f}] px/step, got {speed.tolist()}"
            )
        scenario.speed = speed
    if "headings" in options:
        scenario.heading = np.mod(_array(options["headings"], "headings", (n,)), 2 * math.pi)
    return scenario


def _array(value: object, name: str, shape: tuple[int, ...]) -> np.ndarray:
    return checked_array(value, f"options[{name!r}]", shape, " (one entry per aircraft)")


def check_multi_agent_options(options: dict[str, Any] | None, unknown: str = "raise") -> dict[str, Any]:
    """Validate the keys of a multi-agent ``reset(options=...)``.

    :param unknown: ``"raise"`` (a ``ValueError`` listing the known keys) or ``"warn"`` (warn and drop
        them: PettingZoo's API test resets with an option no env knows).
    """
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict, got {type(options).__name__}")
    extra = sorted(set(options) - set(MULTI_AGENT_OPTIONS))
    if extra:
        message = f"unknown reset option(s) {extra}; a multi-agent FreeFlight env knows {list(MULTI_AGENT_OPTIONS)}"
        if unknown != "warn":
            raise ValueError(message)
        warnings.warn(message + "; ignored", stacklevel=3)
        options = {key: value for key, value in options.items() if key not in extra}
    return options


def flight_seed(airspace_seed: int, aircraft: int, n_aircraft: int) -> int:
    """The flight seed of ``aircraft`` in the airspace scenario ``airspace_seed``."""
    return airspace_seed * n_aircraft + aircraft


def multi_agent_flights(
    n_scenarios: int, n_aircraft: int, base_seed: int = 0, n_routes: int | None = None
) -> list[tuple[int, dict[str, Any] | None]]:
    """The ``(flight seed, options)`` pairs of a paired multi-agent evaluation: every flight of the
    airspace scenarios ``base_seed .. base_seed + n_scenarios - 1``, aircraft by aircraft.

    It equals ``freeflight.paired_scenarios(n_scenarios * n_aircraft, n_routes, base_seed * n_aircraft)``
    when ``n_routes`` is given.

    :param n_scenarios: airspace scenarios, an int >= 1.
    :param n_aircraft: controlled aircraft in each, 1 .. :data:`~freeflight.boundary.MAX_AIRCRAFT`.
    :param base_seed: the first airspace scenario's seed, an int >= 0.
    :param n_routes: route count of every scenario (one int within 0..25), or None: the env's own.
    :raises ValueError: for anything else.
    """
    n_scenarios = checked_int("n_scenarios", n_scenarios, minimum=1, what=" (the number of airspace scenarios)")
    n_aircraft = checked_int("n_aircraft", n_aircraft, minimum=1, what=" (the aircraft of each scenario)")
    if n_aircraft > boundary.MAX_AIRCRAFT:
        raise ValueError(f"n_aircraft must be at most {boundary.MAX_AIRCRAFT} (what the boundary holds), got {n_aircraft}")
    base_seed = checked_int("base_seed", base_seed, minimum=0, what=" (reset seeds are non-negative)")
    if n_routes is not None:
        low, high = sc.validate_n_routes(n_routes, minimum=MultiAgentSettings.MIN_ROUTES)
        if low != high:
            raise ValueError(
                f"n_routes must be one int (the route count of every scenario) or None, got the range {n_routes!r}"
            )
        n_routes = low
    options = None if n_routes is None else {"n_routes": n_routes}
    return [
        (flight_seed(base_seed + s, i, n_aircraft), None if options is None else dict(options))
        for s in range(n_scenarios)
        for i in range(n_aircraft)
    ]
