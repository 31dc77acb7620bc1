"""The robustness study's results as records: which comparison is which attack, and the strongest target.

``robustness.json`` labels each comparison with a text (``"selected pgd-20 0.03"``); the labels are
written from :class:`Cell` records by :func:`cell_label` and read back by looking them up among the
cells of the saved rows (:func:`cells_of`), never by taking the text apart.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple


def targets_of(algorithm: str) -> tuple[str, ...]:
    """The heads an attack on a model of ``algorithm`` can aim at."""
    return ("goal", "safety", "total") if algorithm.split(":")[-1].endswith("SafeDQN") else ("total",)


def st_target_of(algorithm: str) -> str:
    """The strategically-timed attack's target: the safety head where there is one."""
    return "safety" if "safety" in targets_of(algorithm) else "total"


class Cell(NamedTuple):
    """One comparison of the robustness study: a checkpoint under one attack.

    :param checkpoint: ``"selected"`` or ``"last"``.
    :param attack: ``"clean"``, ``"fgsm"``, ``"pgd-<steps>"``, ``"pgd-<steps>x<restarts>"`` or ``"st-pgd-<steps>"``.
    :param epsilon: the attack's budget (0 for clean).
    :param frequency: a strategically-timed attack's nominal frequency; None for the others.
    :param scenarios: the number of test scenarios when the comparison plays only the first ones (the
        worst-case rule's); None: all of them.
    """

    checkpoint: str
    attack: str
    epsilon: float
    frequency: float | None = None
    scenarios: int | None = None

    @property
    def strategic(self) -> bool:
        return self.frequency is not None


def cell_label(cell: Cell) -> str:
    """The comparison's label in ``robustness.json``."""
    on = "" if cell.scenarios is None else f" on {cell.scenarios}"
    if cell.attack == "clean":
        return f"{cell.checkpoint} clean{on}"
    label = f"{cell.checkpoint} {cell.attack} {cell.epsilon:g}"
    return (label if cell.frequency is None else f"{label} f{cell.frequency:g}") + on


def row_cell(row: Mapping[str, Any]) -> Cell:
    """The cell of one row of ``robustness.json`` (one evaluation)."""
    strategic = row["attack"].startswith("st-")
    frequency = row["nominal_frequency"] if strategic else None
    return Cell(row["checkpoint"], row["attack"], row["epsilon"], frequency, row.get("subset"))


def cells_of(output: Mapping[str, Any]) -> dict[str, Cell]:
    """Each comparison label of ``robustness.json`` (``output``) with its cell, in the file's order.

    :raises ValueError: for a comparison that no row was evaluated for.
    """
    known = {cell_label(cell): cell for cell in map(row_cell, output["rows"])}
    unknown = [label for label in output["comparisons"] if label not in known]
    if unknown:
        raise ValueError(f"robustness.json compares {unknown}, which none of its rows evaluated")
    return {label: known[label] for label in output["comparisons"]}


def strongest_rows(output: Mapping[str, Any], checkpoint: str = "selected") -> dict[tuple[str, str, float], dict[str, Any]]:
    """(model, attack, epsilon) -> the comparison's entry (strongest target), every-decision attacks and clean."""
    found = {}
    for label, cell in cells_of(output).items():
        if cell.checkpoint != checkpoint or cell.strategic or cell.scenarios is not None:
            continue
        for model, data in output["comparisons"][label]["models"].items():
            found[(model, cell.attack, cell.epsilon)] = data
    return found
