"""figures/robustness_epsilon.png: the robustness study's collisions and success against epsilon, from ``robustness.json``."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from freeflight.scenario import AIRSPACE_SIZE

from experiments.analysis.robustness import cells_of, strongest_rows
from experiments.figures.common import plt
from experiments.jobs.records import ResultsLayout

MEASURES = (("collision_rate", "collisions (%)"), ("success_rate", "success (%)"))


def strongest_points(output: Mapping[str, Any], checkpoint: str) -> dict[str, list[tuple[float, str, dict[str, Any]]]]:
    """model -> (epsilon, attack, pooled metrics) of the attack with the most collisions at each epsilon, clean at 0."""
    found = strongest_rows(output, checkpoint)
    points: dict[str, list[tuple[float, str, dict[str, Any]]]] = {}
    for model in output["models"]:
        by_epsilon: dict[float, tuple[str, dict[str, Any]]] = {}
        for (m, attack, epsilon), data in found.items():
            pooled = data.get("pooled")
            if m != model or not pooled:
                continue
            best = by_epsilon.get(epsilon)
            if best is None or pooled["collision_rate"] > best[1]["collision_rate"]:
                by_epsilon[epsilon] = (attack, pooled)
        if len(by_epsilon) >= 2:
            points[model] = [(e, a, p) for e, (a, p) in sorted(by_epsilon.items())]
    return points


def figure_epsilon(output: Mapping[str, Any], results: str) -> str | None:
    """Pooled collisions and success (95% CI over episodes) against epsilon, in the observation's units and
    in px, per model under its strongest every-decision attack (selected checkpoint, else the one evaluated);
    epsilon 0 is clean."""
    evaluated = [cell.checkpoint for cell in cells_of(output).values()]
    if not evaluated:
        return None
    checkpoint = "selected" if "selected" in evaluated else evaluated[0]
    points = strongest_points(output, checkpoint)
    if not points:
        return None
    with plt.style.context("default"):
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.4))
        colours = {model: plt.get_cmap("tab10")(i % 10) for i, model in enumerate(output["models"])}
        epsilons = sorted({e for mine in points.values() for e, _, _ in mine})
        for ax, (key, label) in zip(axes, MEASURES, strict=True):
            for model, mine in points.items():
                x = [e * AIRSPACE_SIZE for e, _, _ in mine]
                y = [100 * p[key] for _, _, p in mine]
                low = [100 * (p[key] - p["ci"][key][0]) for _, _, p in mine]
                high = [100 * (p["ci"][key][1] - p[key]) for _, _, p in mine]
                ax.errorbar(x, y, yerr=[low, high], marker="o", capsize=3, color=colours[model], label=model)
            ax.set_xticks([e * AIRSPACE_SIZE for e in epsilons])
            ax.set_xticklabels([f"{e * AIRSPACE_SIZE:g} px\n({e:g})" for e in epsilons])
            ax.set_xlabel("epsilon: px of the 800 px airspace (observation units); 0 = clean")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        attacked = output.get("attack_scenarios", output["scenarios"]["n"])
        fig.suptitle(
            "The strongest every-decision attack per model and epsilon (most collisions over FGSM, PGD and the adaptive "
            f"attack, every target)\n{checkpoint} checkpoints (fine-tunings: last), {output['scenarios']['n']} paired "
            f"10-route scenarios clean and {attacked} under attack, seeds {output['seeds']}; 95% intervals over episodes",
            fontsize=9,
        )
        axes[1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
        folder = ResultsLayout(results).figures
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, "robustness_epsilon.png")
        fig.tight_layout()
        fig.savefig(path, dpi=120, metadata={"Software": None})
        plt.close(fig)
    return path
