"""Where FreeFlight's per-aircraft rules run: NumPy arrays for a batch, or Python floats for one aircraft.

The rules (:mod:`freeflight.dynamics`, :mod:`freeflight.rules`) are written once against a small
namespace ``xp``. :class:`ArrayMath` runs them on arrays of any shape; :class:`ScalarMath` runs the
same operations on Python floats, which for a single env is several times faster than arrays of one
element. Both are IEEE double arithmetic: ``min``/``max``, ``%``, ``cos`` and ``sin`` give NumPy's
results bit for bit. ``hypot`` does not: ``math.hypot`` rounds correctly in cases where ``np.hypot``
is one unit in the last place off, so a goal distance (and the progress shaping built on it) may
differ in its last bit between a single env and a VecEnv, as it always has.
"""

from __future__ import annotations

import math
import operator
from typing import Any

import numpy as np

#: Values of the rules, one per aircraft: a NumPy array (with :class:`ArrayMath`) or a Python scalar (with
#: :class:`ScalarMath`). The namespace passed beside them decides which; a static type cannot tie the two
#: (the namespaces are classes, not instances of one generic protocol), so values are typed ``Any``.
Values = Any


class ArrayMath:
    """The rules' operations on NumPy arrays (``xp`` for a batch)."""

    minimum = np.minimum
    maximum = np.maximum
    mod = np.mod
    cos = np.cos
    sin = np.sin
    hypot = np.hypot
    logical_not = np.logical_not
    where = staticmethod(np.where)
    zeros = staticmethod(np.zeros)

    @staticmethod
    def any(a: Values) -> bool:
        return bool(a.any())

    @staticmethod
    def decision_totals(n: int) -> tuple[np.ndarray, ...]:
        """Fresh totals of a decision: goal part, safety part, conflict steps, env steps, collided, reached, irregular."""
        zeros = np.zeros
        return zeros(n), zeros(n), zeros(n, dtype=int), zeros(n, dtype=int), *(zeros(n, dtype=bool) for _ in range(3))

    @staticmethod
    def column(a: np.ndarray) -> np.ndarray:
        """``a`` with a trailing axis, to broadcast against (..., m) arrays."""
        return a[..., None]

    @staticmethod
    def row_min(a: np.ndarray) -> np.ndarray:
        """The minimum over the last axis of a NaN-free array.

        NumPy's ``min(axis=-1)`` over short rows is several times slower than finding each row's
        ``argmin`` and gathering it (80 against 20 microseconds for 1024 rows of 10); the value is the same.
        """
        rows = a.reshape(-1, a.shape[-1])
        width = rows.shape[1]
        return rows.reshape(-1)[np.arange(0, rows.size, width) + rows.argmin(axis=1)].reshape(a.shape[:-1])


def _minimum(a: Values, b: Values) -> Values:
    # The builtin min(a, b), which returns a unless b < a, without its generic argument handling (5x slower).
    return b if b < a else a


def _maximum(a: Values, b: Values) -> Values:
    return b if b > a else a  # the builtin max(a, b)


def _where(condition: bool, a: Any, b: Any) -> Any:
    return a if condition else b


def _zeros(shape: Any, dtype: type = float) -> Any:
    return dtype(0)


def _decision_totals(n: int) -> tuple[Any, ...]:
    return 0.0, 0.0, 0, 0, False, False, False


def _identity(a: Any) -> Any:
    return a


def _row_min(a: np.ndarray) -> Values:
    return min(a.tolist())  # for one row (1-D) of a few dozen, much cheaper than NumPy's reduction


class ScalarMath:
    """The rules' operations on Python floats and bools (``xp`` for one aircraft)."""

    minimum = staticmethod(_minimum)
    maximum = staticmethod(_maximum)
    mod = staticmethod(operator.mod)
    cos = staticmethod(math.cos)
    sin = staticmethod(math.sin)
    hypot = staticmethod(math.hypot)
    logical_not = staticmethod(operator.not_)
    where = staticmethod(_where)
    zeros = staticmethod(_zeros)
    any = staticmethod(bool)
    column = staticmethod(_identity)
    row_min = staticmethod(_row_min)
    decision_totals = staticmethod(_decision_totals)


Math = type[ArrayMath] | type[ScalarMath]
