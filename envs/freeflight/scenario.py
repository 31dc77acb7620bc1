"""FreeFlight's constants, routes and scenario sampling, shared by every FreeFlight env.

Everything is in the reference code's units: pixels and env steps, with 1 px ~ 30 m.
A scenario (routes, intruder positions, ownship start, goal and the episode's noise) is a pure
function of the random generator it is drawn from, so ``reset(seed=s)`` always gives scenario ``s``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from freeflight.checks import checked_array, checked_finite, checked_int

# --- airspace and separation (px) -----------------------------------------------------------
AIRSPACE_SIZE = 800.0
SPAWN_MARGIN = 50.0  # corners, goals and route ends lie in [50, 750]^2
NMAC_DISTANCE = 5.0  # near mid-air collision: terminal
CONFLICT_DISTANCE = 18.5  # loss of separation
GOAL_RADIUS = 20.0

# --- ownship (px per env step, radians) -------------------------------------------------------
MIN_SPEED = 50.0 / 30.0
MAX_SPEED = 80.0 / 30.0
SPEED_STEP = 5.0 / 30.0
HEADING_STEP = math.radians(5.0)
SPEED_SIGMA = 2.0 / 30.0
HEADING_SIGMA = math.radians(4.0)

# --- intruders ----------------------------------------------------------------------------------
INTRUDER_SPEED = (50.0 + 80.0) / 2.0 / 30.0
MAX_ROUTES = 25

# --- episode -------------------------------------------------------------------------------------
MAX_STEPS = 1000
N_ACTIONS = 9

#: Action ``a`` means speed change ``SPEED_CHANGES[a // 3]`` and heading change ``HEADING_CHANGES[a % 3]``:
#: 0 decelerate+left, 1 decelerate+keep, 2 decelerate+right, 3 keep+left, 4 keep+keep, 5 keep+right,
#: 6 accelerate+left, 7 accelerate+keep, 8 accelerate+right. "Left" turns counter-clockwise
#: (y up). Reshaping 9 per-action values to (3, 3) gives rows = speed, columns = heading.
SPEED_CHANGES = (-1, 0, 1)
HEADING_CHANGES = (1, 0, -1)
ACTION_NAMES = tuple(f"{s}+{h}" for s in ("decelerate", "keep", "accelerate") for h in ("left", "keep", "right"))

#: Spawn corners, counter-clockwise from the bottom left (y up). The ownship heads for the centre.
CORNERS = np.array(
    [
        [SPAWN_MARGIN, SPAWN_MARGIN],
        [AIRSPACE_SIZE - SPAWN_MARGIN, SPAWN_MARGIN],
        [AIRSPACE_SIZE - SPAWN_MARGIN, AIRSPACE_SIZE - SPAWN_MARGIN],
        [SPAWN_MARGIN, AIRSPACE_SIZE - SPAWN_MARGIN],
    ]
)
CORNER_HEADINGS = np.array([math.atan2(AIRSPACE_SIZE / 2 - y, AIRSPACE_SIZE / 2 - x) % (2 * math.pi) for x, y in CORNERS])

#: Intruders never start closer than this to the ownship's start (px).
MIN_START_SEPARATION = 2.0 * CONFLICT_DISTANCE
#: Routes shorter than this are redrawn when a route set is generated (px).
MIN_ROUTE_LENGTH = 300.0

NRoutes = int | tuple[int, int]


def validate_n_routes(n_routes: object, name: str = "n_routes", minimum: int = 1) -> tuple[int, int]:
    """Return ``(low, high)`` for an int or an inclusive ``(low, high)`` range, both within ``minimum``..25.

    :param minimum: the fewest routes allowed: 1 for the single env (its ownship needs an intruder),
        0 for the multi-agent env (the other aircraft are traffic enough).
    :raises ValueError: for anything else.
    """
    if isinstance(n_routes, (int, np.integer)) and not isinstance(n_routes, bool):
        low = high = int(n_routes)
    elif (
        isinstance(n_routes, (tuple, list))
        and len(n_routes) == 2
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in n_routes)
    ):
        low, high = int(n_routes[0]), int(n_routes[1])
        if low > high:
            raise ValueError(f"{name} range must have low <= high, got {tuple(n_routes)!r}")
    else:
        raise ValueError(
            f"{name} must be an int or a (low, high) pair of ints within {minimum}..{MAX_ROUTES}, got {n_routes!r}"
        )
    if low < minimum or high > MAX_ROUTES:
        raise ValueError(f"{name} must lie within {minimum}..{MAX_ROUTES}, got {n_routes!r}")
    return low, high


def side_point(side: int, t: float) -> tuple[float, float]:
    """The point ``t`` (px, in [50, 750]) of a side of the [50, 750]^2 square: 0 the bottom (t, 50), 1 the right
    (750, t), 2 the top (t, 750), 3 the left (50, t)."""
    low, high = SPAWN_MARGIN, AIRSPACE_SIZE - SPAWN_MARGIN
    return (t, low) if side == 0 else (high, t) if side == 1 else (t, high) if side == 2 else (low, t)


def generate_routes(rng: np.random.Generator, n_routes: int) -> np.ndarray:
    """Draw ``n_routes`` straight routes, each from one side of the [50, 750]^2 square to another side.

    :return: array of shape (n_routes, 2, 2): ``routes[i, 0]`` is the start, ``routes[i, 1]`` the end point.
    """
    routes = np.empty((n_routes, 2, 2))
    low, high = SPAWN_MARGIN, AIRSPACE_SIZE - SPAWN_MARGIN
    for i in range(n_routes):
        while True:
            # Python floats, not small arrays: a crowded multi-agent respawn draws this up to 100 times.
            start_side, end_side = rng.choice(4, size=2, replace=False).tolist()
            start, end = side_point(start_side, rng.uniform(low, high)), side_point(end_side, rng.uniform(low, high))
            if np.hypot(end[0] - start[0], end[1] - start[1]) >= MIN_ROUTE_LENGTH:
                break
        routes[i] = start, end
    return routes


def route_catalogue(route_seed: int = 0) -> np.ndarray:
    """The fixed set of 25 routes: an episode with ``n`` routes flies the first ``n`` of them.

    :param route_seed: an int >= 0.
    """
    seed = checked_int("route_seed", route_seed, minimum=0, what=" (a generator seed)")
    return generate_routes(np.random.default_rng(seed), MAX_ROUTES)


def route_velocities(routes: np.ndarray) -> np.ndarray:
    """Constant intruder velocity on each route (px per step), pointing from start to end."""
    direction = routes[:, 1] - routes[:, 0]
    return direction / np.linalg.norm(direction, axis=1, keepdims=True) * INTRUDER_SPEED


def exit_distance(start: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """Distance (px) an intruder flies from its route start until it leaves the airspace."""
    with np.errstate(divide="ignore", invalid="ignore"):
        to_high = np.where(velocity > 0, (AIRSPACE_SIZE - start) / velocity, np.inf)
        to_low = np.where(velocity < 0, -start / velocity, np.inf)
    steps = np.minimum(to_high, to_low).min(axis=1)
    return steps * INTRUDER_SPEED


@dataclass
class Scenario:
    """One episode's starting state and noise. Arrays are float64, positions in px."""

    routes: np.ndarray  # (n, 2, 2)
    intruder_position: np.ndarray  # (n, 2)
    intruder_velocity: np.ndarray  # (n, 2)
    ownship_position: np.ndarray  # (2,)
    ownship_speed: float
    ownship_heading: float
    goal: np.ndarray  # (2,)
    corner: int  # -1 when the start was placed by hand
    noise: np.ndarray  # (max_steps, 2): speed and heading noise for each env step, already scaled

    @property
    def n_routes(self) -> int:
        return len(self.routes)


def sample_scenario(
    rng: np.random.Generator,
    n_routes: int,
    catalogue: np.ndarray,
    random_routes: bool,
    max_steps: int,
    noise_scale: float,
) -> Scenario:
    """Draw one scenario. The order of the draws is part of the seeding contract: change it and seeds change meaning."""
    routes = generate_routes(rng, n_routes) if random_routes else catalogue[:n_routes].copy()
    corner = int(rng.integers(4))
    speed = float(rng.uniform(MIN_SPEED, MAX_SPEED))
    goal = rng.uniform(SPAWN_MARGIN, AIRSPACE_SIZE - SPAWN_MARGIN, size=2)
    velocity = route_velocities(routes)
    own = CORNERS[corner]
    position = place_intruders(rng, routes, velocity, own[None])
    noise = draw_noise(rng, max_steps, noise_scale)
    return Scenario(
        routes=routes,
        intruder_position=position,
        intruder_velocity=velocity,
        ownship_position=own.copy(),
        ownship_speed=speed,
        ownship_heading=float(CORNER_HEADINGS[corner]),
        goal=goal,
        corner=corner,
        noise=noise,
    )


def place_intruders(rng: np.random.Generator, routes: np.ndarray, velocity: np.ndarray, aircraft: np.ndarray) -> np.ndarray:
    """Starting positions (n, 2) of the route intruders: each at a uniform point of its route's cycle,
    redrawn (up to 100 times) while within :data:`MIN_START_SEPARATION` of any of the controlled
    ``aircraft`` (m, 2). Part of the seeding contract: the draws come in this order.

    An intruder still too close after 100 draws (only crowded multi-agent airspaces come near it) is
    drawn uniformly from the stretches of its route's cycle that are clear, or, where none is, put
    where its route is farthest from every aircraft.
    """
    path = exit_distance(routes[:, 0], velocity)
    direction = velocity / INTRUDER_SPEED
    position = routes[:, 0] + rng.uniform(size=(len(routes), 1)) * path[:, None] * direction
    for attempt in range(101):
        gap = np.hypot(*(position[:, None, :] - aircraft[None, :, :]).transpose(2, 0, 1)).min(axis=1)
        too_close = gap < MIN_START_SEPARATION
        if not too_close.any() or attempt == 100:
            break
        k = int(too_close.sum())
        position[too_close] = routes[too_close, 0] + rng.uniform(size=(k, 1)) * path[too_close, None] * direction[too_close]
    for i in np.flatnonzero(too_close).tolist():
        stretches = clear_stretches(routes[i, 0], direction[i], float(path[i]), aircraft)
        s = draw_on(rng, stretches) if stretches else farthest_along(routes[i, 0], direction[i], float(path[i]), aircraft)
        position[i] = routes[i, 0] + s * direction[i]
    return position


def clear_stretches(
    start: np.ndarray, direction: np.ndarray, length: float, avoid: np.ndarray, separation: float = MIN_START_SEPARATION
) -> list[tuple[float, float]]:
    """The stretches ``(s0, s1)`` of the segment ``start + s * direction``, 0 <= s <= ``length`` (``direction``
    a unit vector), that keep at least ``separation`` px from every point of ``avoid`` (m, 2)."""
    offset = avoid - start
    along = offset @ direction
    across = np.maximum((offset**2).sum(axis=1) - along**2, 0.0)
    near = across < separation**2
    # Widened by a micrometre, so that a point drawn at a stretch's end clears the separation despite rounding.
    half = np.sqrt(separation**2 - across[near]) + 1e-6
    stretches, reached = [], 0.0
    for low, high in sorted(zip((along[near] - half).tolist(), (along[near] + half).tolist(), strict=True)):
        if low > reached:
            stretches.append((reached, min(low, length)))
        reached = max(reached, high)
        if reached >= length:
            break
    if reached < length:
        stretches.append((reached, length))
    return [(s0, s1) for s0, s1 in stretches if s1 > s0]


def draw_on(rng: np.random.Generator, stretches: list[tuple[float, float]]) -> float:
    """A point drawn uniformly from ``stretches`` (non-empty), as its distance ``s`` along the segment."""
    lengths = np.array([s1 - s0 for s0, s1 in stretches])
    ends = np.cumsum(lengths)
    u = float(rng.uniform(0.0, ends[-1]))
    index = min(int(np.searchsorted(ends, u, side="right")), len(stretches) - 1)
    s0, s1 = stretches[index]
    return min(s0 + u - float(ends[index] - lengths[index]), s1)


def farthest_along(start: np.ndarray, direction: np.ndarray, length: float, avoid: np.ndarray) -> float:
    """The point of the segment (on a 1 px grid) farthest from its nearest point of ``avoid``; the first of equals."""
    s = np.linspace(0.0, length, max(2, int(length) + 1))
    points = start + s[:, None] * direction
    return float(s[np.hypot(*(points[:, None, :] - avoid[None, :, :]).transpose(2, 0, 1)).min(axis=1).argmax()])


def draw_episode(
    rng: np.random.Generator,
    n_routes_range: tuple[int, int],
    options: dict | None,
    catalogue: np.ndarray,
    random_routes: bool,
    max_steps: int,
    noise_scale: float,
    fixed_count: int | None = None,
) -> Scenario:
    """What ``reset`` does, for one env: the route count, the scenario, then any hand placement.

    :param fixed_count: the route count a "global" observation was built for (None for "knn").
    """
    options = check_options(options)
    if "n_routes" in options:
        low, high = validate_n_routes(options["n_routes"], "options['n_routes']")
    else:
        low, high = n_routes_range
    n_routes = int(rng.integers(low, high + 1)) if low != high else low
    scenario = apply_placement(sample_scenario(rng, n_routes, catalogue, random_routes, max_steps, noise_scale), options)
    if fixed_count is not None and scenario.n_routes != fixed_count:
        raise ValueError(f"observation='global' was built for {fixed_count} routes; this episode asks for {scenario.n_routes}")
    return scenario


def draw_noise(rng: np.random.Generator, max_steps: int, noise_scale: float) -> np.ndarray:
    """Zero-mean Gaussian speed and heading noise for every env step of an episode, drawn up front."""
    if noise_scale == 0.0:
        return np.zeros((max_steps, 2))
    noise = rng.standard_normal((max_steps, 2))
    noise *= np.array([SPEED_SIGMA, HEADING_SIGMA]) * noise_scale
    return noise


_PLACEMENT_KEYS = ("routes", "intruder_positions", "ownship_position", "ownship_heading", "ownship_speed", "goal")


def apply_placement(scenario: Scenario, options: dict) -> Scenario:
    """Overwrite parts of a sampled scenario with hand-placed values from ``reset(options=...)``.

    Keys: ``routes`` (n, 2, 2) start/end points, ``intruder_positions`` (n, 2), ``ownship_position`` (2,),
    ``ownship_heading`` (radians, counter-clockwise from +x), ``ownship_speed`` (px/step), ``goal`` (2,).
    """
    if "routes" in options:
        routes = _as_array(options["routes"], "routes", (-1, 2, 2))
        if not 1 <= len(routes) <= MAX_ROUTES:
            raise ValueError(f"options['routes'] must hold 1..{MAX_ROUTES} routes, got {len(routes)}")
        if np.any(routes < 0) or np.any(routes > AIRSPACE_SIZE):
            raise ValueError(
                f"options['routes'] must run between points of the airspace [0, {AIRSPACE_SIZE:g}]^2, got {routes.tolist()}"
            )
        if np.any(np.hypot(*(routes[:, 1] - routes[:, 0]).T) == 0):
            raise ValueError("options['routes'] holds a route whose start equals its end")
        scenario.routes = routes
        scenario.intruder_velocity = route_velocities(routes)
        scenario.intruder_position = routes[:, 0].copy()
    if "intruder_positions" in options:
        positions = _as_array(options["intruder_positions"], "intruder_positions", (-1, 2))
        if len(positions) != scenario.n_routes:
            raise ValueError(
                f"options['intruder_positions'] needs one position per route ({scenario.n_routes}), got {len(positions)}"
            )
        scenario.intruder_position = positions
    if "ownship_position" in options:
        scenario.ownship_position = _as_array(options["ownship_position"], "ownship_position", (2,))
        scenario.corner = -1
    if "ownship_heading" in options:
        heading = checked_finite("options['ownship_heading']", options["ownship_heading"], "a finite number (radians)")
        scenario.ownship_heading = heading % (2 * math.pi)
    if "ownship_speed" in options:
        speed = checked_finite("options['ownship_speed']", options["ownship_speed"], "a finite number (px/step)")
        if not MIN_SPEED <= speed <= MAX_SPEED:
            raise ValueError(f"options['ownship_speed'] must lie in [{MIN_SPEED:.4f}, {MAX_SPEED:.4f}] px/step, got {speed}")
        scenario.ownship_speed = speed
    if "goal" in options:
        scenario.goal = _as_array(options["goal"], "goal", (2,))
    for key in ("ownship_position", "goal", "intruder_positions"):
        if key in options:
            value = getattr(scenario, {"intruder_positions": "intruder_position"}.get(key, key))
            if np.any(value < 0) or np.any(value > AIRSPACE_SIZE):
                raise ValueError(
                    f"options[{key!r}] must lie inside the airspace [0, {AIRSPACE_SIZE:g}]^2, got {value.tolist()}"
                )
    return scenario


def _as_array(value: object, name: str, shape: Sequence[int]) -> np.ndarray:
    return checked_array(value, f"options[{name!r}]", shape)


def placement_keys() -> tuple[str, ...]:
    return _PLACEMENT_KEYS


def check_options(options: dict | None) -> dict:
    """Validate the keys of ``reset(options=...)``."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict, got {type(options).__name__}")
    unknown = set(options) - {"n_routes", *_PLACEMENT_KEYS}
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(unknown)}; expected any of {['n_routes', *_PLACEMENT_KEYS]}")
    return options
