"""Checks of numeric arguments, shared by the attacks, the timings, the wrappers and the evaluation.

A number is any ``numbers.Real`` (Python and NumPy floats and ints alike) and an integer any
``numbers.Integral``; ``bool`` is neither, although Python counts it as an int.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np


def is_real(value: Any) -> bool:
    """``value`` is a real number (NumPy scalars included) and not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def is_integer(value: Any) -> bool:
    """``value`` is an integer (NumPy integers included) and not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_real(
    value: Any,
    name: str,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    meaning: str = "",
) -> float:
    """``value`` as a float, or a ValueError that says what ``name`` must be.

    :param value: the argument.
    :param name: its name, for the message.
    :param low: lower bound, or None.
    :param high: upper bound, or None.
    :param low_open: the lower bound itself is excluded.
    :param high_open: the upper bound itself is excluded.
    :param meaning: what the number is, appended to the message (for instance "an l-inf budget").
    """
    ok = is_real(value) and math.isfinite(float(value))
    if ok and low is not None:
        ok = float(value) > low if low_open else float(value) >= low
    if ok and high is not None:
        ok = float(value) < high if high_open else float(value) <= high
    if not ok:
        bounds = []
        if low is not None:
            bounds.append(f"{'>' if low_open else '>='} {low:g}")
        if high is not None:
            bounds.append(f"{'<' if high_open else '<='} {high:g}")
        expected = "a finite number" + (f" {' and '.join(bounds)}" if bounds else "")
        raise ValueError(f"{name} must be {expected}{f' ({meaning})' if meaning else ''}, got {value!r}")
    return float(value)


def check_integer(value: Any, name: str, minimum: int | None = None) -> int:
    """``value`` as an int, or a ValueError that says what ``name`` must be.

    :param value: the argument.
    :param name: its name, for the message.
    :param minimum: smallest allowed value, or None.
    """
    if not is_integer(value) or (minimum is not None and int(value) < minimum):
        expected = "an int" + (f" >= {minimum}" if minimum is not None else "")
        raise ValueError(f"{name} must be {expected}, got {value!r}")
    return int(value)


def check_bool(value: Any, name: str) -> bool:
    """``value`` as a bool (NumPy bools included), or a ValueError: a string such as ``"no"`` is not quietly True.

    :param value: the argument.
    :param name: its name, for the message.
    """
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a bool (True or False), got {value!r}")
    return bool(value)


def check_key(value: Any, name: str) -> str:
    """``value`` as an info key, or a ValueError: a key is a non-empty string.

    :param value: the argument.
    :param name: its name, for the message.
    """
    if not isinstance(value, str) or not value:
        raise ValueError(f"{name} must be a non-empty string (an info key), got {value!r}")
    return value
