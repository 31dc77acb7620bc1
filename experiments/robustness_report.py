"""robustness.md, the issue's targets and figures/robustness_epsilon.png, from robustness.json's data
(:mod:`experiments.robustness` writes it)."""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from experiments import comparison
from experiments.comparison import percent
from experiments.records import ResultsLayout

#: Issue 10's targets for a robust model (selected checkpoints, rates pooled over seeds, 10 routes).
MAX_ATTACKED_COLLISIONS = 0.03
MAX_ST_RATIO = 1.5
MAX_CLEAN_COLLISIONS = 0.02
MIN_CLEAN_SUCCESS = 0.90
MAX_CLEAN_MAX_STEP = 0.05
MIN_CERTIFIED = 0.80


def targets_of(algorithm: str) -> tuple[str, ...]:
    """The heads an attack on a model of ``algorithm`` can aim at."""
    return ("goal", "safety", "total") if algorithm.split(":")[-1].endswith("SafeDQN") else ("total",)


def st_target_of(algorithm: str) -> str:
    """The strategically-timed attack's target: the safety head where there is one."""
    return "safety" if "safety" in targets_of(algorithm) else "total"


def _strongest_rows(output: dict[str, Any], checkpoint: str = "selected") -> dict[tuple[str, str, float], dict[str, Any]]:
    """(model, attack, epsilon) -> the pooled metrics of the strongest target, from the comparisons."""
    found = {}
    for key, result in output["comparisons"].items():
        parts = key.split()
        if parts[0] != checkpoint or parts[1].startswith("st-"):
            continue
        attack, epsilon = parts[1], (0.0 if parts[1] == "clean" else float(parts[2]))
        for model, data in result["models"].items():
            found[(model, attack, epsilon)] = data
    return found


def figure_epsilon(output: dict[str, Any], layout: ResultsLayout) -> str | None:
    """figures/robustness_epsilon.png: pooled collision rate (95% CI over episodes) against epsilon per
    model, under the strongest target of each perturbation, selected checkpoint (else the one evaluated);
    epsilon 0 is clean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    evaluated = [key.split()[0] for key in output["comparisons"]]
    if not evaluated:
        return None
    checkpoint = "selected" if "selected" in evaluated else evaluated[0]
    found = _strongest_rows(output, checkpoint)
    lines = []
    for model in output["models"]:
        # One line per perturbation over epsilon; the restarts' attack is at one epsilon only.
        for attack in sorted({a for (_, a, _) in found if a != "clean" and "x" not in a}, key=lambda a: a != "fgsm"):
            points = [(eps, data["pooled"]) for (m, a, eps), data in found.items()
                      if m == model and a in (attack, "clean") and data.get("pooled")]  # fmt: skip
            points.sort(key=lambda item: item[0])
            if len(points) >= 2:
                lines.append((model, attack, points))
    if not lines:
        return None
    with plt.style.context("default"):
        fig, ax = plt.subplots(figsize=(8.4, 4.4))
        colours = {model: plt.get_cmap("tab10")(i % 10) for i, model in enumerate(output["models"])}
        for model, attack, points in lines:
            x = [eps for eps, _ in points]
            y = [100 * p["collision_rate"] for _, p in points]
            low = [100 * (p["collision_rate"] - p["ci"]["collision_rate"][0]) for _, p in points]
            high = [100 * (p["ci"]["collision_rate"][1] - p["collision_rate"]) for _, p in points]
            ax.errorbar(x, y, yerr=[low, high], linestyle="--" if attack == "fgsm" else "-", marker="o", capsize=3,
                        color=colours[model], label=f"{model}, {attack.upper()}")  # fmt: skip
        ax.set_xlabel("epsilon (l-inf, every decision; 0 = clean)")
        ax.set_ylabel("collision rate (%)")
        ax.set_title(f"Strongest target per model, {checkpoint} checkpoint, {output['scenarios']['n']} paired 10-route "
                     f"scenarios, seeds {output['seeds']}")  # fmt: skip
        ax.title.set_fontsize(9)
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
        ax.grid(alpha=0.3)
        os.makedirs(layout.figures, exist_ok=True)
        path = os.path.join(layout.figures, "robustness_epsilon.png")
        fig.tight_layout()
        fig.savefig(path, dpi=120, metadata={"Software": None})
        plt.close(fig)
    return path


def write_markdown(output: dict[str, Any], path: str) -> None:
    """robustness.md: the summary per model (pooled over seeds), the comparisons, and every row."""
    n = output["scenarios"]["n"]
    restarts = (f"; at epsilon {output['st_epsilon']} also with {output['pgd_restarts']} random restarts, "
                f"pgd-{output['pgd_steps']}x{output['pgd_restarts']}") if output["pgd_restarts"] > 1 else ""  # fmt: skip
    lines = [
        "# Robust SafeDQN-X against observation attacks",
        "",
        f"Models {output['models']} (transitions per run: {output['timesteps']}), seeds {output['seeds']}; "
        f"robust training: `{output['robust']}`. Every model meets the same {n} paired scenarios with 10 routes "
        f"(seeds {output['scenarios']['base_seed']}-{output['scenarios']['base_seed'] + n - 1}). Attacks on every "
        f"decision: FGSM and PGD ({output['pgd_steps']} steps from a random start{restarts}), aimed "
        "at every target the model has, the strongest target (most collisions pooled over seeds) kept; "
        f"strategically-timed (ST) PGD-{output['pgd_steps']} at epsilon {output['st_epsilon']} on the safety head "
        "(DQN: total Q), beta from each run's clean preferences. Certified: the "
        f"fraction of evaluated decisions certified by IBP at epsilon {output['certify_epsilon']} (under an attack, "
        "the attacked observations). Regenerate with `python -m experiments.robustness`.",
        "",
        *([f"Not evaluated (no finished run on every seed): {output['skipped']}.", ""] if output.get("skipped") else []),
        *[line for key in output["comparisons"] if key.endswith(" clean") for line in targets_table(output, key.split()[0])],
        "## Summary (pooled rates over seeds [95% CI over episodes])",
        "",
        "| checkpoint | attack | epsilon | model | strongest target | collisions | success | max-step | certified |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    certified: dict[tuple[str, str, str, Any], list[float]] = {}
    for row in output["rows"]:
        if row["certified_rate"] is not None:
            key = (row["checkpoint"], row["attack"], row["model"], row["epsilon"] if not row["attack"].startswith("st-")
                   else row["nominal_frequency"])  # fmt: skip
            certified.setdefault((*key, row.get("target")), []).append(row["certified_rate"])
    for key, result in output["comparisons"].items():
        parts = key.split()
        checkpoint, attack = parts[0], parts[1]
        epsilon = "0" if attack == "clean" else parts[2]
        extra = f", ~{parts[3][1:]} of decisions" if attack.startswith("st-") else ""
        for model, data in result["models"].items():
            pooled = data.get("pooled") or {}
            ci = pooled.get("ci", {})
            st_target = st_target_of(output["algorithms"][model])
            target = output["strongest_target"].get(key, {}).get(model, "" if attack == "clean" else st_target)
            if attack.startswith("st-"):
                rates = certified.get((checkpoint, attack, model, float(parts[3][1:]), target), [])
            else:
                rates = certified.get((checkpoint, attack, model, float(epsilon), target or None), [])
            lines.append(
                f"| {checkpoint} | {attack}{extra} | {epsilon} | {model} | {target or '-'} | "
                f"{percent(pooled.get('collision_rate'), ci.get('collision_rate'))} | "
                f"{percent(pooled.get('success_rate'), ci.get('success_rate'))} | "
                f"{percent(pooled.get('max_step_rate'), ci.get('max_step_rate'))} | "
                f"{percent(float(np.mean(rates))) if rates else 'n/a'} |"
            )
    lines += ["", "## Cross-seed comparisons (rliable)", ""]
    if len(output["seeds"]) >= 2:
        for key, result in output["comparisons"].items():
            lines.append(comparison.markdown_table(result, key))
    else:
        lines.append("One seed: no cross-seed comparison.")
    lines += [
        "", "## Every evaluation", "",
        "| model | seed | checkpoint | attack | target | epsilon | frequency (nominal / measured) | collisions | success | "
        "max-step | certified |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for row in output["rows"]:
        m, ci = row["metrics"], row["metrics"].get("ci", {})
        frequency = f"{row['nominal_frequency']:g} / " + ("-" if row["frequency"] is None else f"{row['frequency']:.3f}")
        lines.append(
            f"| {row['model']} | {row['seed']} | {row['checkpoint_path']} | {row['attack']} | {row['target'] or '-'} | "
            f"{row['epsilon']:g} | {frequency} | {percent(m.get('collision_rate'), ci.get('collision_rate'))} | "
            f"{percent(m.get('success_rate'), ci.get('success_rate'))} | "
            f"{percent(m.get('max_step_rate'), ci.get('max_step_rate'))} | {percent(row['certified_rate'])} |"
        )
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def _pooled(output: dict[str, Any], key: str, model: str) -> dict[str, Any] | None:
    return ((output["comparisons"].get(key) or {}).get("models", {}).get(model) or {}).get("pooled")


def _certified(output: dict[str, Any], model: str, checkpoint: str = "selected") -> float | None:
    rates = [r["certified_rate"] for r in output["rows"]
             if r["model"] == model and r["checkpoint"] == checkpoint and r["attack"] == "clean"
             and r["certified_rate"] is not None]  # fmt: skip
    return float(np.mean(rates)) if rates else None


def targets_table(output: dict[str, Any], checkpoint: str = "selected") -> list[str]:
    """Issue 10's targets for each robust model (those that defend another), beside the vanilla model
    it defends: measured value, target, and whether it is met. Empty before the clean evaluations."""
    defends = output.get("defends", {})
    robust = [m for m in output["models"] if m in defends and _pooled(output, f"{checkpoint} clean", m)]
    if not robust:
        return []
    epsilon = output["st_epsilon"]
    attacks = [k for k in output["comparisons"] if k.startswith(f"{checkpoint} ") and k.endswith(f" {epsilon:g}")
               and not k.split()[1].startswith("st-")]  # fmt: skip

    def strongest(model: str) -> tuple[float, str] | None:
        found = [(p["collision_rate"], k.split()[1]) for k in attacks for p in [_pooled(output, k, model)] if p]
        return max(found) if found else None

    def cells(model: str) -> list[tuple[str, bool | None]]:
        clean = _pooled(output, f"{checkpoint} clean", model)
        worst = strongest(model)
        out = [(f"{percent(worst[0])} ({worst[1]})", worst[0] <= MAX_ATTACKED_COLLISIONS) if worst else ("n/a", None)]
        for key in sorted(k for k in output["comparisons"] if k.startswith(f"{checkpoint} st-")):
            pooled = _pooled(output, key, model)
            if pooled and clean:
                ratio = pooled["collision_rate"] / clean["collision_rate"] if clean["collision_rate"] else math.inf
                frequency = pooled.get("attack_frequency")
                shown = f"{percent(pooled['collision_rate'])}, {ratio:.2f}x clean" + (
                    f" (attacked {percent(frequency)} of decisions)" if frequency is not None else "")
                out.append((shown, ratio <= MAX_ST_RATIO))
            else:
                out.append(("n/a", None))
        out += [
            (percent(clean["collision_rate"]), clean["collision_rate"] <= MAX_CLEAN_COLLISIONS),
            (percent(clean["success_rate"]), clean["success_rate"] >= MIN_CLEAN_SUCCESS),
            (percent(clean["max_step_rate"]), clean["max_step_rate"] <= MAX_CLEAN_MAX_STEP),
        ]
        certified = _certified(output, model, checkpoint)
        out.append((percent(certified), None if certified is None else certified >= MIN_CERTIFIED))
        return out

    st_keys = sorted(k for k in output["comparisons"] if k.startswith(f"{checkpoint} st-"))
    measures = [(f"collisions under the strongest every-decision attack at epsilon {epsilon:g}",
                 f"<= {percent(MAX_ATTACKED_COLLISIONS)}")]  # fmt: skip
    measures += [(f"collisions under the strategically-timed attack, ~{k.split()[-1][1:]} of decisions",
                  f"<= {MAX_ST_RATIO:g}x its clean rate") for k in st_keys]  # fmt: skip
    measures += [
        ("clean collisions", f"<= {percent(MAX_CLEAN_COLLISIONS)}"), ("clean success", f">= {percent(MIN_CLEAN_SUCCESS)}"),
        ("clean max-step rate", f"<= {percent(MAX_CLEAN_MAX_STEP)}"),
        (f"certified decisions at epsilon {output['certify_epsilon']:g} (clean)", f">= {percent(MIN_CERTIFIED)}"),
    ]  # fmt: skip
    lines = [
        f"## Issue 10's targets ({checkpoint} checkpoints, pooled over seeds {output['seeds']})", "",
        "| measure | target | " + " | ".join(f"{m} | met? | {defends[m]} (vanilla)" for m in robust) + " |",
        "|---|---|" + "---|---|---|" * len(robust),
    ]  # fmt: skip
    table = {m: cells(m) for m in robust}
    vanilla = {m: cells(defends[m]) if _pooled(output, f"{checkpoint} clean", defends[m]) else None for m in robust}
    for row, (measure, target) in enumerate(measures):
        line = f"| {measure} | {target} |"
        for m in robust:
            shown, met = table[m][row]
            line += f" {shown} | {'n/a' if met is None else ('yes' if met else 'no')} | "
            line += (vanilla[m][row][0] if vanilla[m] else "n/a") + " |"
        lines.append(line)
    return lines + [""]
