"""What every figure shares: matplotlib without a display, and reading a results folder's saved numbers.

The figures are byte-for-byte reproducible for a given matplotlib and FreeType: the Agg PNG writer
stores no timestamp, matplotlib's own default style is used whatever the user's matplotlibrc says,
and every input is read in a fixed order.
"""

from __future__ import annotations

import os
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the Agg backend)

from experiments.jobs.records import ResultsLayout, read_json  # noqa: E402

__all__ = ["matplotlib", "plt", "read_output", "save_figure"]


def read_output(results: str, name: str) -> Any:
    """A saved output of the results folder (``routes.json``, ...), or ``[]`` when the folder has none."""
    path = ResultsLayout(results).output(name)
    return read_json(path) if os.path.exists(path) else []


def save_figure(figure: Any, results: str, name: str, dpi: int = 110) -> str:
    """Lay ``figure`` out, write it as ``results``/figures/``name`` and close it; return the path."""
    folder = ResultsLayout(results).figures
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, name)
    figure.tight_layout()
    figure.savefig(path, dpi=dpi)
    plt.close(figure)
    return path
