"""FreeFlight's observation: its layout, its scaling and bounds, and the choice of the aircraft it shows.

Layout, per controlled aircraft: ``m`` other aircraft (x, y, vx, vy each), then the aircraft's own x,
y, vx, vy, speed and heading, then its goal's x, y; ``4 * m + 8`` float32 values. Positions are
divided by the airspace size, velocities map [-v_max, v_max] to [0, 1], speed maps [v_min, v_max]
to [0, 1] and heading [0, 2 pi) to [0, 1). With relative positions the other aircraft's and the
goal's x, y are relative to the aircraft and lie in [-1, 1].

With the neighbour mask, ``m`` values follow the other-aircraft block, one per slot: 1 where the slot
shows an aircraft, 0 where it pads (fewer others than ``m``; the slot's four features are then what
they are without the mask: the farthest other repeated, or the phantom of an aircraft alone). That is
``5 * m + 8`` values, ``[others (4 m) | mask (m) | own (8)]``: the layout that
``sb3_safedqn.common.neighbour_attention.NeighbourAttentionExtractor(n_neighbours=m, neighbour_dim=4)`` reads.
"""

from __future__ import annotations

import math

import numpy as np

from freeflight import scenario as sc
from freeflight.backend import Values

POSITION_SCALE = 1.0 / sc.AIRSPACE_SIZE
VELOCITY_SCALE = 1.0 / (2 * sc.MAX_SPEED)
SPEED_SCALE = 1.0 / (sc.MAX_SPEED - sc.MIN_SPEED)
HEADING_SCALE = 1.0 / (2 * math.pi)
OWN_FEATURES = 8


def observation_size(n_observed: int, neighbour_mask: bool = False) -> int:
    """Values in an observation that shows ``n_observed`` other aircraft (and their mask)."""
    return (5 if neighbour_mask else 4) * n_observed + OWN_FEATURES


def observation_bounds(
    n_observed: int, relative_positions: bool, neighbour_mask: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature ``(low, high)`` bounds of an observation that shows ``n_observed`` other aircraft (the mask in [0, 1])."""
    low = np.zeros(observation_size(n_observed, neighbour_mask), dtype=np.float32)
    high = np.ones(observation_size(n_observed, neighbour_mask), dtype=np.float32)
    if relative_positions:
        low[: 4 * n_observed].reshape(n_observed, 4)[:, :2] = -1.0
        low[-2:] = -1.0
    return low, high


def observation_blocks(
    obs: np.ndarray, n_observed: int, neighbour_mask: bool
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Views of a batch of observations (rows, size): the others (rows, m, 4), the mask (rows, m) or None, own (rows, 8)."""
    m = n_observed
    others = obs[:, : 4 * m].reshape(len(obs), m, 4)
    return others, (obs[:, 4 * m : 5 * m] if neighbour_mask else None), obs[:, obs.shape[1] - OWN_FEATURES :]


def write_mask(out: np.ndarray, counts: np.ndarray) -> None:
    """The neighbour mask ``out`` (rows, m): slot ``j`` of a row is 1 when ``j < counts[row]`` (an aircraft) and 0
    past it (padding). :func:`mask_of_one` is the same rule for one aircraft."""
    np.less(np.arange(out.shape[1]), counts[:, None], out=out, casting="unsafe")


def mask_of_one(count: int, m: int) -> list[float]:
    """:func:`write_mask` for one aircraft with ``count`` others: ``m`` floats, 1.0 for each slot that shows one."""
    shown = min(count, m)
    return [1.0] * shown + [0.0] * (m - shown)


def nearest_slots(distances: np.ndarray, counts: np.ndarray, k: int, may_pad: bool = True) -> np.ndarray:
    """The slots of the ``k`` nearest of each row's ``counts`` candidates, nearest first (ties by slot).

    ``distances`` is (rows, slots) with each row's unused slots farther than every used one. A row
    with fewer than ``k`` candidates repeats its farthest one. :func:`nearest_of_one` is the same rule
    for one row in Python floats.

    :param may_pad: False when the caller knows that every row has at least ``k`` candidates.
    """
    rows, slots = distances.shape
    if 4 * k <= slots and rows >= 32:
        # A few of many, in many rows: pick the nearest k times over. argmin takes the first of equals,
        # so the order is exactly the stable sort's, at a fraction of its cost.
        order = np.empty((rows, k), dtype=np.int64)
        remaining = distances.copy()
        flat, offsets = remaining.reshape(-1), np.arange(rows) * slots
        for j in range(k):
            order[:, j] = nearest = remaining.argmin(axis=1)
            flat[offsets + nearest] = np.inf
    else:
        order = distances.argsort(axis=1, kind="stable")
    if may_pad and (k > slots or (counts < k).any()):
        # Column j holds the j-th nearest, or the row's farthest candidate past its count.
        ranks = np.minimum(np.arange(k)[None, :], counts[:, None] - 1)
        return order.reshape(-1)[ranks + (np.arange(rows) * order.shape[1])[:, None]]
    return order[:, :k]


def nearest_of_one(distances: list[float], count: int, k: int) -> list[int]:
    """:func:`nearest_slots` for one row held in a Python list: the slots of the ``k`` nearest of the
    ``count`` candidates (Python's sort is stable: ties by slot), the farthest repeated past ``count``."""
    order = sorted(range(len(distances)), key=distances.__getitem__)
    if count < k:
        return [order[min(j, count - 1)] for j in range(k)]
    return order[:k]


def write_others(
    out: np.ndarray,
    positions: np.ndarray,
    velocity_features: np.ndarray,
    origin: np.ndarray | None = None,
) -> None:
    """Write the other-aircraft block ``out`` (rows, m, 4) from complex ``positions`` (rows, m) and their
    complex scaled velocities (rows, m), both gathers (C-contiguous); ``origin`` (rows,) complex makes the
    positions relative to it. :func:`others_of_one` is the same layout for one aircraft in Python floats."""
    if origin is not None:
        positions = positions - origin[:, None]
    out[..., :2] = complex_pairs(positions) * POSITION_SCALE
    out[..., 2:] = complex_pairs(velocity_features)


def others_of_one(
    positions: list[complex], velocity_features: list[complex], slots: list[int] | range, origin: complex | None
) -> list[float]:
    """:func:`write_others` for one aircraft in Python floats: the x, y, vx, vy of each slot of ``slots``,
    from the complex ``positions`` and scaled velocities of every slot; ``origin`` makes the positions
    relative to it. IEEE double arithmetic, value for value what the arrays compute."""
    values: list[float] = []
    for slot in slots:
        position, velocity = positions[slot], velocity_features[slot]
        if origin is not None:
            position = position - origin
        values += (position.real * POSITION_SCALE, position.imag * POSITION_SCALE, velocity.real, velocity.imag)
    return values


def complex_pairs(z: np.ndarray) -> np.ndarray:
    """A C-contiguous complex array's (real, imag) as a trailing axis of two floats: a view, no copy."""
    return z.view(np.float64).reshape(z.shape + (2,))


def own_features(
    x: Values,
    y: Values,
    speed: Values,
    heading: Values,
    cos: Values,
    sin: Values,
    goal_x: Values,
    goal_y: Values,
    relative_positions: bool,
) -> tuple[Values, ...]:
    """The aircraft's own 8 features (arrays, or floats for one aircraft); ``cos`` and ``sin`` are those of ``heading``."""
    if relative_positions:
        goal_x, goal_y = goal_x - x, goal_y - y
    return (
        x * POSITION_SCALE,
        y * POSITION_SCALE,
        (speed * cos + sc.MAX_SPEED) * VELOCITY_SCALE,
        (speed * sin + sc.MAX_SPEED) * VELOCITY_SCALE,
        (speed - sc.MIN_SPEED) * SPEED_SCALE,
        heading * HEADING_SCALE,
        goal_x * POSITION_SCALE,
        goal_y * POSITION_SCALE,
    )
