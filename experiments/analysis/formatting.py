"""The one formatter of rates and Markdown tables that every study's report uses."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any


def percent(value: Any, ci: Sequence[float] | None = None, digits: int = 1, missing: str = "n/a") -> str:
    """A rate as a percentage (``0.0123`` -> ``"1.2%"``), with its interval if given (``"1.2% [0.8, 1.7]"``).

    :param value: a fraction; None or NaN is ``missing``.
    :param ci: the interval's two ends, as fractions.
    :param digits: decimals of the percentage and of the interval.
    :param missing: the text for a missing value.
    """
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return missing
    text = f"{100 * value:.{digits}f}%"
    return text if not ci else f"{text} [{100 * ci[0]:.{digits}f}, {100 * ci[1]:.{digits}f}]"


def small_percent(value: float) -> str:
    """A rate with two decimals below 1%, one above (``"0.25%"``, ``"1.4%"``)."""
    return percent(value, digits=2 if value < 0.01 else 1)


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    """A Markdown table's lines: the header, its rule, one line per row (cells as given, joined by ``|``)."""
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(map(str, r)) + " |" for r in rows),
    ]
