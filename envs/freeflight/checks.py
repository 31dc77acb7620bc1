"""The argument checks of every FreeFlight env: one check, and one message, for each kind of mistake.

Each raises a ``ValueError`` (or a ``TypeError`` for a value of the wrong kind of thing) that names the
argument, says what was expected and shows what was given, before the value can reach NumPy. The module
imports nothing of ``freeflight``: every other module may use it.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

#: A scenario queue's entry after its check: ``(seed, options, tag)``.
QueueEntry = tuple[int | None, dict[str, Any] | None, Any]


def is_int(value: Any) -> bool:
    """An int or a NumPy integer, not a bool."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_real(value: Any) -> bool:
    """A real number (int, float or their NumPy kinds), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def checked_int(name: str, value: Any, minimum: int | None = None, what: str = "") -> int:
    """``value`` as an int, or a ValueError naming ``name``.

    :param minimum: the smallest value allowed (None: any).
    :param what: what the value is, for the message (" (the number of scenarios)").
    """
    if not is_int(value) or (minimum is not None and value < minimum):
        bound = "" if minimum is None else f" >= {minimum}"
        raise ValueError(f"{name} must be an int{bound}{what}, got {value!r}")
    return int(value)


def checked_bool(name: str, value: Any) -> bool:
    """``value`` as a bool (a Python or NumPy bool), or a ValueError naming ``name``."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a bool, got {value!r}")
    return bool(value)


def checked_finite(name: str, value: Any, what: str = "a finite number (int or float, not bool)") -> float:
    """``value`` as a finite float, or a ValueError naming ``name``."""
    if not (is_real(value) and math.isfinite(value)):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return float(value)


def checked_seed(name: str, value: Any) -> int | None:
    """A reset seed: None, or an int >= 0 (a NumPy integer becomes an int), or a ValueError naming ``name``."""
    if value is None:
        return None
    return checked_int(name, value, minimum=0, what=" (reset seeds are non-negative) or None")


def checked_array(value: Any, name: str, shape: Sequence[int], what: str = " (-1: any)") -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (-1: any length), or a ValueError naming ``name``.

    :param what: what the shape means, for the message.
    """
    expected = tuple(shape)
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers of shape {expected}{what}, got {value!r}") from None
    if array.ndim != len(expected) or any(e not in (-1, s) for e, s in zip(expected, array.shape, strict=False)):
        raise ValueError(f"{name} must have shape {expected}{what}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    return array


def check_render_mode(render_mode: Any, modes: Sequence[str]) -> None:
    """``render_mode`` must be None or one of ``modes``."""
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode must be None or one of {list(modes)}, got {render_mode!r}")


def check_action(action: Any, n_actions: int) -> int:
    """Return the action as an int in ``0 .. n_actions - 1``, or raise a ValueError that says what was given."""
    if type(action) is int and 0 <= action < n_actions:  # the common case, first: a step's cost counts
        return action
    if is_int(action):
        value = int(action)
    elif isinstance(action, np.ndarray) and action.size == 1 and np.issubdtype(action.dtype, np.integer):
        value = int(action.reshape(()))
    else:
        raise ValueError(f"action must be an int in Discrete({n_actions}) (0..{n_actions - 1}), got {action!r}")
    if not 0 <= value < n_actions:
        raise ValueError(f"action must lie in Discrete({n_actions}) (0..{n_actions - 1}), got {value}")
    return value


def checked_actions(actions: Any, n_rows: int, n_actions: int, rows: str = "") -> np.ndarray:
    """``actions`` as ``n_rows`` ints in ``Discrete(n_actions)``, or a ValueError saying what they are.

    :param actions: shape (n_rows,) or (n_rows, 1), an integer dtype.
    :param n_rows: the VecEnv's rows.
    :param rows: what a row is, for the message (" (one per aircraft)").
    """
    actions = np.asarray(actions)
    if actions.shape not in ((n_rows,), (n_rows, 1)) or not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(
            f"actions must be {n_rows} ints in Discrete({n_actions}){rows}, "
            f"got shape {actions.shape} and dtype {actions.dtype}"
        )
    actions = actions.reshape(n_rows)
    bad = (actions < 0) | (actions >= n_actions)
    if bad.any():
        raise ValueError(f"actions must lie in Discrete({n_actions}) (0..{n_actions - 1}); got {actions[bad].tolist()}")
    return actions


def checked_queue(
    scenarios: Iterable[tuple[int | None, dict[str, Any] | None]], tags: Iterable[Any] | None, noun: str = "scenario"
) -> list[QueueEntry]:
    """The ``(seed, options, tag)`` entries of a scenario queue, every one checked before any is queued.

    :param scenarios: ``(seed, options)`` pairs: seed an int >= 0 or None, options a dict or None.
    :param tags: one label per pair, or None.
    :param noun: what a pair is called in the error messages ("scenario", "flight").
    :raises TypeError: for something that is not such a pair, or options that are not a dict.
    :raises ValueError: for a bad seed, or as many tags as pairs.
    """
    if isinstance(scenarios, (str, bytes, dict)) or not isinstance(scenarios, Iterable):
        raise TypeError(f"{noun}s must be an iterable of (seed, options) pairs, got {scenarios!r}")
    scenarios = list(scenarios)
    if tags is not None and (isinstance(tags, (str, bytes)) or not isinstance(tags, Iterable)):
        raise TypeError(f"tags must be an iterable with one label per {noun}, or None, got {tags!r}")
    tag_list = [None] * len(scenarios) if tags is None else list(tags)
    if len(tag_list) != len(scenarios):
        raise ValueError(f"got {len(tag_list)} tags for {len(scenarios)} {noun}s")
    checked = []
    for scenario, tag in zip(scenarios, tag_list, strict=True):
        if isinstance(scenario, str) or not isinstance(scenario, Sequence) or len(scenario) != 2:
            raise TypeError(f"a {noun} must be a (seed, options) pair, got {scenario!r}")
        seed, options = scenario
        if seed is not None and not (is_int(seed) and seed >= 0):
            raise ValueError(f"a {noun}'s seed must be an int >= 0 or None, got {seed!r}")
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"a {noun}'s options must be a dict or None, got {options!r}")
        checked.append((None if seed is None else int(seed), options, tag))
    return checked


def checked_rows(indices: Any, n_rows: int, noun: str = "envs") -> list[int]:
    """The row indices that ``indices`` (an iterable of ints) names, checked (negative ones count from the
    end, as in a list).

    :param noun: what a row is, for the message ("envs", "rows").
    """
    if isinstance(indices, (str, bytes)) or not isinstance(indices, Iterable):
        raise TypeError(f"env indices must be None, an int or a sequence of ints, got {indices!r}")
    rows = []
    for index in indices:
        if not is_int(index):
            raise TypeError(f"env indices must be ints, got {index!r}")
        if not -n_rows <= index < n_rows:
            raise IndexError(f"env index {index} is out of range for {n_rows} {noun} (0..{n_rows - 1})")
        rows.append(int(index) % n_rows)
    return rows
