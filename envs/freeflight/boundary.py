"""Where multi-agent flights start: the boundary of the [50, 750]^2 square, with every start kept
:data:`~freeflight.scenario.MIN_START_SEPARATION` (37 px) from the aircraft around it.

The boundary is four sides of 700 px (2,800 px). A point on it is ``(side, t)`` with ``t`` in [50, 750],
the sides numbered as :func:`freeflight.scenario.generate_routes` draws them: 0 the bottom (t, 50),
1 the right (750, t), 2 the top (t, 750), 3 the left (50, t).

Capacity: a side holds ``floor(700 / 37) = 18`` gaps of 37 px, so :data:`START_LATTICE`, 18 points
a side with the corners, holds :data:`MAX_AIRCRAFT` = 72 starts, any of which are 37 px apart (38.9 px
along a side, 55 px across a corner). No placement holds more than ``2800 / 37 = 75``. Random starts
jam before that (at 51 to 62 starts in a simulation of 300 airspaces): a start can block up to
``37 (1 + sqrt 2) = 89 px`` of the boundary (one 26 px from a corner blocks both sides), so only
``1 + 2800 // 89 = 32`` starts are certain to leave room for one more.
"""

from __future__ import annotations

import math

import numpy as np

from freeflight import scenario as sc

LOW, HIGH = sc.SPAWN_MARGIN, sc.AIRSPACE_SIZE - sc.SPAWN_MARGIN
SIDE_LENGTH = HIGH - LOW
#: The most starts the boundary holds 37 px apart, as :data:`START_LATTICE` places them.
MAX_AIRCRAFT = 4 * int(SIDE_LENGTH // sc.MIN_START_SEPARATION)
#: Start positions (72, 2) px, 37 px apart or more: 18 a side, counter-clockwise from the bottom left corner.
START_LATTICE: np.ndarray
#: The side of each lattice point (a corner counts for the side that starts at it).
LATTICE_SIDES: np.ndarray


def point(side: int, t: float) -> np.ndarray:
    """The point ``t`` (px, in [50, 750]) of ``side`` (:func:`freeflight.scenario.side_point`)."""
    return np.array(sc.side_point(side, t))


def _lattice() -> tuple[np.ndarray, np.ndarray]:
    per_side = MAX_AIRCRAFT // 4
    steps = np.arange(per_side) * (SIDE_LENGTH / per_side)
    # Counter-clockwise: bottom left to right, right bottom to top, top right to left, left top to bottom.
    walks = ((0, LOW + steps), (1, LOW + steps), (2, HIGH - steps), (3, HIGH - steps))
    points = [point(side, t) for side, ts in walks for t in ts]
    sides = [side for side, ts in walks for _ in ts]
    return np.array(points), np.array(sides)


START_LATTICE, LATTICE_SIDES = _lattice()
#: Each side as a segment: where its t = 50 end lies, and its direction of increasing t.
_SIDE_STARTS = np.array([(LOW, LOW), (HIGH, LOW), (LOW, HIGH), (LOW, LOW)])
_SIDE_DIRECTIONS = np.array([(1.0, 0.0), (0.0, 1.0), (1.0, 0.0), (0.0, 1.0)])


def free_intervals(avoid: np.ndarray) -> list[tuple[int, float, float]]:
    """The parts ``(side, t0, t1)`` of the boundary at least 37 px from every point of ``avoid`` (m, 2)."""
    return [
        (side, LOW + s0, LOW + s1)
        for side in range(4)
        for s0, s1 in sc.clear_stretches(_SIDE_STARTS[side], _SIDE_DIRECTIONS[side], SIDE_LENGTH, avoid)
    ]


def free_point(rng: np.random.Generator, avoid: np.ndarray) -> tuple[int, np.ndarray] | None:
    """A point ``(side, position)`` drawn uniformly from the boundary that is 37 px clear of ``avoid``, or
    None where none is."""
    intervals = free_intervals(avoid)
    if not intervals:
        return None
    # The sides laid end to end, so that one draw is uniform over all that is clear.
    stretches = [(side * SIDE_LENGTH + t0 - LOW, side * SIDE_LENGTH + t1 - LOW) for side, t0, t1 in intervals]
    s = sc.draw_on(rng, stretches)
    side = min(int(s // SIDE_LENGTH), 3)
    return side, point(side, LOW + s - side * SIDE_LENGTH)


def farthest_point(avoid: np.ndarray) -> tuple[int, np.ndarray]:
    """The point of the boundary (on a 1 px grid) farthest from its nearest point of ``avoid``; the first of equals."""
    best: tuple[float, int, np.ndarray] | None = None
    for side in range(4):
        s = sc.farthest_along(_SIDE_STARTS[side], _SIDE_DIRECTIONS[side], SIDE_LENGTH, avoid)
        candidate = point(side, LOW + s)
        gap = float(np.hypot(*(avoid - candidate).T).min())
        if best is None or gap > best[0]:
            best = (gap, side, candidate)
    assert best is not None
    return best[1], best[2]


def goal_for(rng: np.random.Generator, side: int, start: np.ndarray) -> np.ndarray:
    """A goal for a flight that starts at ``start`` on ``side``, drawn as a route's end is: on another side,
    at least :data:`~freeflight.scenario.MIN_ROUTE_LENGTH` away."""
    while True:
        end_side = (side + 1 + int(rng.integers(3))) % 4
        goal = point(end_side, float(rng.uniform(LOW, HIGH)))
        if math.hypot(*(goal - start)) >= sc.MIN_ROUTE_LENGTH:
            return goal
