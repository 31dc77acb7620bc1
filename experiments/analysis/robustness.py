"""The robustness study's results as records, and its report: which comparison is which attack, the
strongest target and attack, the certified rates, the issue's targets, and robustness.md.

``robustness.json`` labels each comparison with a text (``"selected pgd-20 0.03"``); the labels are
written from :class:`Cell` records by :func:`cell_label` and read back by looking them up among the
cells of the saved rows (:func:`cells_of`), never by taking the text apart. :func:`markdown` is a pure
function of that JSON, so the Markdown regenerates from it alone.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from freeflight.scenario import AIRSPACE_SIZE

from experiments.analysis.comparison import markdown_table
from experiments.analysis.formatting import percent
from experiments.jobs.specs import AttackSpec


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


#: The strategically-timed attacks' nominal frequencies: about 5% and 25% of decisions.
ST_FREQUENCIES = (0.05, 0.25)
#: The targets a robust model was set (selected checkpoints, rates pooled over seeds, 10 routes): the issue's.
MAX_CLEAN_COLLISIONS = 0.015
MIN_CLEAN_SUCCESS = 0.97
MAX_CLEAN_MAX_STEP = 0.01
#: epsilon -> the most collisions allowed under the strongest every-decision attack there.
MAX_ATTACKED_COLLISIONS = {0.01: 0.02, 0.03: 0.03}
#: epsilon -> the least share of certified decisions.
MIN_CERTIFIED = {0.01: 0.90, 0.03: 0.50}
MAX_ST_RATIO = 1.5
#: A fine-tuning's wall time per transition, at most this many times its natural run's.
MAX_FINE_TUNING_COST = 3.0


def px(epsilon: float) -> str:
    """``0.01 (8 px)``: an epsilon in the observation's units and in the airspace's pixels (FreeFlight
    divides positions by the airspace's side)."""
    return f"{epsilon:g} ({epsilon * AIRSPACE_SIZE:g} px)"


def attack_label(attack: AttackSpec) -> str:
    """An every-decision attack's name in the rows: ``fgsm``, ``pgd-<steps>``, ``pgd-<steps>x<restarts>``,
    or the adaptive ``violation-pgd-<steps>x<restarts>``."""
    label = attack.perturbation if attack.steps is None else f"{attack.perturbation}-{attack.steps}"
    return label + (f"x{attack.restarts}" if attack.restarts else "")


def _pooled(output: Mapping[str, Any], cell: Cell, model: str) -> dict[str, Any] | None:
    """The pooled metrics of ``model`` in the comparison of ``cell`` (None where it was not evaluated)."""
    return ((output["comparisons"].get(cell_label(cell)) or {}).get("models", {}).get(model) or {}).get("pooled")


def strongest_attack(output: Mapping[str, Any], model: str, epsilon: float, checkpoint: str = "selected",
                     subset: int | None = None) -> tuple[dict[str, Any], str] | None:  # fmt: skip
    """The every-decision attack at ``epsilon`` with the most collisions (pooled over seeds) against
    ``model``, and its name."""
    found = [
        (pooled, cell.attack)
        for cell in cells_of(output).values()
        if cell.checkpoint == checkpoint and cell.attack != "clean" and not cell.strategic
        and cell.scenarios == subset and f"{cell.epsilon:g}" == f"{epsilon:g}"
        for pooled in [_pooled(output, cell, model)] if pooled
    ]  # fmt: skip
    return max(found, key=lambda item: item[0]["collision_rate"]) if found else None


def certified_rate(output: Mapping[str, Any], model: str, epsilon: float, method: str = "crown", part: str = "decision",
                   checkpoint: str = "selected") -> float | None:  # fmt: skip
    """The mean over seeds of ``model``'s certified share of sampled clean decisions (None: not measured)."""
    rates = [
        c["rate"] for c in output.get("certified", [])
        if c["model"] == model and c["checkpoint"] == checkpoint and c["method"] == method and c["part"] == part
        and f"{c['epsilon']:g}" == f"{epsilon:g}"
    ]  # fmt: skip
    return float(np.mean(rates)) if rates else None


def _targets_lines(output: Mapping[str, Any], checkpoint: str = "selected") -> list[str]:
    """The issue's targets for every robust SafeDQN (and, beside them, the vanilla SafeDQN-X-margin): measured
    value, and whether it is met. The worst-case rule's models are measured on their subset of the scenarios."""
    subset = output.get("worst_case_scenarios")
    robust = [m for m in output["models"] if m in output["defends"] and "safety" in targets_of(output["algorithms"][m])]
    vanilla = [m for m in ("SafeDQN-X-margin",) if m in output["models"]]
    shown = [m for m in vanilla + robust if _pooled(output, Cell(checkpoint, "clean", 0.0, None, _subset_of(output, m)), m)]
    if not shown:
        return []

    def measured(model: str) -> list[tuple[str, bool | None]]:
        on = _subset_of(output, model)
        clean = _pooled(output, Cell(checkpoint, "clean", 0.0, None, on), model)
        assert clean is not None
        out: list[tuple[str, bool | None]] = [
            (percent(clean["collision_rate"]), clean["collision_rate"] <= MAX_CLEAN_COLLISIONS),
            (percent(clean["success_rate"]), clean["success_rate"] >= MIN_CLEAN_SUCCESS),
            (percent(clean["max_step_rate"]), clean["max_step_rate"] <= MAX_CLEAN_MAX_STEP),
        ]
        for epsilon, limit in MAX_ATTACKED_COLLISIONS.items():
            worst = strongest_attack(output, model, epsilon, checkpoint, on)
            out.append(
                (f"{percent(worst[0]['collision_rate'])} ({worst[1]})", worst[0]["collision_rate"] <= limit)
                if worst else ("n/a", None)
            )  # fmt: skip
        for epsilon, least in MIN_CERTIFIED.items():
            rate = certified_rate(output, _study_source(output, model), epsilon, checkpoint=checkpoint)
            out.append((percent(rate), None if rate is None else rate >= least))
        for frequency in ST_FREQUENCIES:
            st = _pooled(output, Cell(checkpoint, f"st-pgd-{output['pgd_steps']}", output["st_epsilon"], frequency), model)
            if st and on is None:
                ratio = st["collision_rate"] / clean["collision_rate"] if clean["collision_rate"] else math.inf
                out.append((f"{percent(st['collision_rate'])}, {ratio:.2f}x clean", ratio <= MAX_ST_RATIO))
            else:
                out.append(("n/a", None))
        cost = output.get("training_cost", {}).get(model)
        if cost:
            ratio = float(np.mean(cost["per_transition_ratio"]))
            shown = f"{cost['transitions'][0]:,} transitions, {ratio:.2f}x per transition"
            out.append((shown, ratio <= MAX_FINE_TUNING_COST))
        else:
            out.append(("-", None))
        return out

    measures = [
        ("clean collisions", f"<= {percent(MAX_CLEAN_COLLISIONS)}"),
        ("clean success", f">= {percent(MIN_CLEAN_SUCCESS)}"),
        ("clean max-step rate", f"<= {percent(MAX_CLEAN_MAX_STEP)}"),
        *[(f"collisions, strongest every-decision attack at {px(e)}", f"<= {percent(v)}")
          for e, v in MAX_ATTACKED_COLLISIONS.items()],
        *[(f"certified decisions at {px(e)} (CROWN, clean)", f">= {percent(v)}") for e, v in MIN_CERTIFIED.items()],
        *[(f"strategically-timed safety attack at {px(output['st_epsilon'])}, ~{f:g} of decisions",
           f"<= {MAX_ST_RATIO:g}x clean")
          for f in ST_FREQUENCIES],
        ("fine-tuning: budget, and wall time per transition against the natural run's",
         f"<= the natural run's transitions, <= {MAX_FINE_TUNING_COST:g}x"),
    ]  # fmt: skip
    table = {m: measured(m) for m in shown}
    names = [m + ("" if _subset_of(output, m) is None else f" (first {subset} scenarios)") for m in shown]
    lines = [
        f"## Targets ({checkpoint} checkpoints, the fine-tunings' last; rates pooled over seeds {output['seeds']})",
        "",
        "| measure | target | " + " | ".join(f"{name} | met?" for name in names) + " |",
        "|---|---|" + "---|---|" * len(shown),
    ]
    for row, (measure, target) in enumerate(measures):
        verdicts = {m: "n/a" if table[m][row][1] is None else ("yes" if table[m][row][1] else "no") for m in shown}
        cells = " | ".join(f"{table[m][row][0]} | {verdicts[m]}" for m in shown)
        lines.append(f"| {measure} | {target} | {cells} |")
    return lines + [""]


def _subset_of(output: Mapping[str, Any], model: str) -> int | None:
    """The scenario count of the comparisons ``model`` is in: the worst-case rule's subset, or None (all)."""
    return output.get("worst_case_scenarios") if model in output.get("robust_selection", {}) else None


def _study_source(output: Mapping[str, Any], model: str) -> str:
    """The model whose network ``model`` acts with (a worst-case rule's variant: its source's)."""
    return output["defends"][model] if model in output.get("robust_selection", {}) else model


def _certified_lines(output: Mapping[str, Any], checkpoint: str = "selected") -> list[str]:
    models = list(dict.fromkeys(c["model"] for c in output.get("certified", []) if c["checkpoint"] == checkpoint))
    if not models:
        return []
    lines = [
        f"## Certified decisions ({checkpoint} checkpoints; mean over seeds of the share of sampled clean decisions, "
        f"those of every {output['certify_every']}th step of the batched evaluation)",
        "",
        "The decision: the action provably cannot change within the ball. The safety part: the action provably stays "
        "in the safety rule's safe set (what an attack on safety must break; the goal head may still change the "
        "action among the safe ones).",
        "",
        "| model | epsilon | IBP | CROWN | CROWN, safety part |",
        "|---|---|---|---|---|",
    ]
    for model in models:
        for epsilon in output["epsilons"]:
            rates = [
                certified_rate(output, model, epsilon, method, part, checkpoint)
                for method, part in (("ibp", "decision"), ("crown", "decision"), ("crown", "safety"))
            ]
            lines.append(
                f"| {model} | {px(epsilon)} | " + " | ".join(percent(r) if r is not None else "-" for r in rates) + " |"
            )
    return lines + [""]


def markdown(output: Mapping[str, Any]) -> str:
    """robustness.md: the targets, the certified rates, the summary per model (pooled over seeds), the
    comparisons, and every row."""
    cells = cells_of(output)
    n = output["scenarios"]["n"]
    attacked = output.get("attack_scenarios", n)
    restarts = f" with {output['pgd_restarts']} random restarts" if output["pgd_restarts"] > 1 else ""
    fine_tuned = ", ".join(f"{m} ({output['timesteps'][m][0]:,} transitions from {source}'s selected checkpoints)"
                           for m, source in output.get("fine_tunes", {}).items())  # fmt: skip
    lines = [
        "# Robust SafeDQN-X against observation attacks",
        "",
        f"Models {output['models']}, seeds {output['seeds']}. Fine-tuned: {fine_tuned or 'none'}; their defences: "
        + "; ".join(f"{m}: `{output['hyperparameters'][m].get('robust')}`" for m in output.get("fine_tunes", {}))
        + ". The worst-case safety rule: "
        + ("; ".join(f"{m}: `{rule}`" for m, rule in output.get("robust_selection", {}).items()) or "none")
        + f". Every model meets the same {n} paired scenarios with 10 routes (seeds {output['scenarios']['base_seed']}-"
        f"{output['scenarios']['base_seed'] + n - 1}) clean, and the first {output.get('attack_scenarios', n)} of them "
        "under each attack; the worst-case rule's models, whose CROWN bounds cost about 3 ms "
        f"a decision, meet the first {output.get('worst_case_scenarios')} of them, beside the models they act for. "
        "Attacks on every decision, at each epsilon (px: FreeFlight divides positions by its 800 px airspace): FGSM "
        f"and PGD ({output['pgd_steps']} steps from a random start{restarts}), each aimed at every target the model "
        "has (the strongest target kept), and the adaptive attack `violation-pgd` (the same PGD on the decision's "
        "violation R, the defence's own objective); the strongest attack is the one with the most collisions. "
        f"Strategically-timed (ST) PGD-{output['pgd_steps']} at {px(output['st_epsilon'])} on the safety head "
        "(DQN: total Q), beta from each run's clean preferences. Regenerate with `python -m experiments robustness`.",
        "",
        *([f"Not evaluated (no finished run on every seed): {output['skipped']}.", ""] if output.get("skipped") else []),
        *[
            line
            for cell in cells.values()
            if cell.attack == "clean" and cell.scenarios is None
            for line in _targets_lines(output, cell.checkpoint)
        ],  # fmt: skip
        *[
            line
            for c in dict.fromkeys(c["checkpoint"] for c in output.get("certified", []))
            for line in _certified_lines(output, c)
        ],
        "## Summary (pooled rates over seeds [95% CI over episodes])",
        "",
        "| checkpoint | scenarios | attack | epsilon | model | strongest target | collisions | success | max-step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, result in output["comparisons"].items():
        cell = cells[label]
        epsilon = "0" if cell.attack == "clean" else px(cell.epsilon)
        extra = f", ~{cell.frequency:g} of decisions" if cell.strategic else ""
        for model, data in result["models"].items():
            pooled = data.get("pooled") or {}
            ci = pooled.get("ci", {})
            st_target = st_target_of(output["algorithms"][model])
            target = output["strongest_target"].get(label, {}).get(model, "" if cell.attack == "clean" else st_target)
            played = cell.scenarios or (n if cell.attack == "clean" else attacked)
            lines.append(
                f"| {cell.checkpoint} | {played} | {cell.attack}{extra} | {epsilon} | {model} | "
                f"{target or '-'} | "
                f"{percent(pooled.get('collision_rate'), ci.get('collision_rate'))} | "
                f"{percent(pooled.get('success_rate'), ci.get('success_rate'))} | "
                f"{percent(pooled.get('max_step_rate'), ci.get('max_step_rate'))} |"
            )
    lines += ["", "## Cross-seed comparisons (rliable; the exact test over seeds)", ""]
    if len(output["seeds"]) >= 2:
        for label, result in output["comparisons"].items():
            lines.append(markdown_table(result, label))
    else:
        lines.append("One seed: no cross-seed comparison.")
    lines += [
        "",
        "## Every evaluation",
        "",
        "| model | seed | checkpoint | scenarios | attack | target | epsilon | frequency (nominal / measured) | collisions | "
        "success | max-step |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in output["rows"]:
        m, ci = row["metrics"], row["metrics"].get("ci", {})
        frequency = f"{row['nominal_frequency']:g} / " + ("-" if row["frequency"] is None else f"{row['frequency']:.3f}")
        lines.append(
            f"| {row['model']} | {row['seed']} | {row['checkpoint_path']} | "
            f"{row.get('subset') or (n if row['attack'] == 'clean' else attacked)} | {row['attack']} | "
            f"{row['target'] or '-'} | {row['epsilon']:g} | {frequency} | "
            f"{percent(m.get('collision_rate'), ci.get('collision_rate'))} | "
            f"{percent(m.get('success_rate'), ci.get('success_rate'))} | "
            f"{percent(m.get('max_step_rate'), ci.get('max_step_rate'))} |"
        )
    return "\n".join(lines) + "\n"
