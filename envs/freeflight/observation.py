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

    ``distances`` is (rows, slots) of non-negative finite distances, with each row's unused slots farther
    than every used one. A row with fewer than ``k`` candidates repeats its farthest one. This is the order
    of a stable argsort; :func:`nearest_of_one` is the same rule for one row in Python floats.

    :param may_pad: False when the caller knows that every row has at least ``k`` candidates.
    """
    rows, slots = distances.shape
    # Which way is fastest depends on the shape (benchmarks/nearest_slots.py); they all give the same slots.
    if rows >= 32 and 4 * k <= slots:
        # A few of many: pick the nearest k times over. argmin takes the first of equals, so the order is
        # exactly the stable sort's, at a fraction of its cost.
        order = np.empty((rows, k), dtype=np.int64)
        remaining = distances.copy()
        flat, offsets = remaining.reshape(-1), np.arange(rows) * slots
        for j in range(k):
            order[:, j] = nearest = remaining.argmin(axis=1)
            flat[offsets + nearest] = np.inf
    elif rows >= 32 and slots > 16:
        order = _sorted_by_packed_keys(distances, counts, min(k + 1, slots))
    else:
        order = distances.argsort(axis=1, kind="stable")
    if may_pad and (k > slots or (counts < k).any()):
        # Column j holds the j-th nearest, or the row's farthest candidate past its count.
        ranks = np.minimum(np.arange(k)[None, :], counts[:, None] - 1)
        return order.reshape(-1)[ranks + (np.arange(rows) * order.shape[1])[:, None]]
    return order[:, :k]


def _sorted_by_packed_keys(distances: np.ndarray, counts: np.ndarray, first: int) -> np.ndarray:
    """The ``first`` columns of each row's stable argsort, by one sort of packed keys: a non-negative float's bits
    order as an int64's, so each distance with its lowest mantissa bits replaced by its slot number sorts by
    distance, then slot. NumPy sorts values with SIMD, several times faster than an argsort of short rows.

    Distances that differ only in those lowest bits (relative gap below 2^-45) would sort by slot instead: the
    rows where two of the candidates among the first ``first`` have equal keys above the slot bits, and differ
    in distance, take the stable argsort instead. So the order is exactly the stable argsort's."""
    rows, slots = distances.shape
    bits = max(1, (slots - 1).bit_length())
    slot_bits = np.int64((1 << bits) - 1)
    keys = np.ascontiguousarray(distances, dtype=np.float64).view(np.int64) & ~slot_bits
    keys |= np.arange(slots, dtype=np.int64)
    # Sorted as the floats they still are (the same order): NumPy's float64 sort is the faster one.
    keys.view(np.float64).sort(axis=1)
    head = keys[:, :first]
    order = head & slot_bits
    if first > 1:
        level = head >> bits
        # Only candidates (the first ``counts`` in order) can be misplaced: past them the slots are padding.
        suspect = (level[:, 1:] == level[:, :-1]) & (np.arange(1, first) < counts[:, None])
        if suspect.any():
            near = np.flatnonzero(suspect.any(axis=1))
            ordered = np.take_along_axis(distances[near], order[near], axis=1)
            ties = (ordered[:, 1:] == ordered[:, :-1]) | ~suspect[near]  # exact ties: already in slot order
            redo = near[~ties.all(axis=1)]
            if len(redo):
                order[redo] = distances[redo].argsort(axis=1, kind="stable")[:, :first]
    return order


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
    # x + iy and vx + ivy side by side are the floats x, y, vx, vy: one block, cast into ``out`` at once. Every
    # operation runs on whole rows: NumPy's loops over a trailing axis of two values cost more than the arithmetic.
    pairs = np.empty(positions.shape + (2,), dtype=np.complex128)
    pairs[..., 0] = (positions.view(np.float64) * POSITION_SCALE).view(np.complex128)
    pairs[..., 1] = velocity_features
    out[...] = pairs.view(np.float64).reshape(out.shape)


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
