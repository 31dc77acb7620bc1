"""figures/robustness_epsilon.png: the robustness study's collisions against epsilon, from ``robustness.json``."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from experiments.analysis.robustness import cells_of, strongest_rows
from experiments.figures.common import plt
from experiments.jobs.records import ResultsLayout


def figure_epsilon(output: Mapping[str, Any], results: str) -> str | None:
    """Pooled collision rate (95% CI over episodes) against epsilon per model, under the strongest target
    of each perturbation, selected checkpoint (else the one evaluated); epsilon 0 is clean."""
    evaluated = [cell.checkpoint for cell in cells_of(output).values()]
    if not evaluated:
        return None
    checkpoint = "selected" if "selected" in evaluated else evaluated[0]
    found = strongest_rows(output, checkpoint)
    lines = []
    for model in output["models"]:
        # One line per perturbation over epsilon; the restarts' attack is at one epsilon only.
        for attack in sorted({a for (_, a, _) in found if a != "clean" and "x" not in a}, key=lambda a: a != "fgsm"):
            points = [
                (eps, data["pooled"])
                for (m, a, eps), data in found.items()
                if m == model and a in (attack, "clean") and data.get("pooled")
            ]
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
            ax.errorbar(
                x,
                y,
                yerr=[low, high],
                linestyle="--" if attack == "fgsm" else "-",
                marker="o",
                capsize=3,
                color=colours[model],
                label=f"{model}, {attack.upper()}",
            )
        ax.set_xlabel("epsilon (l-inf, every decision; 0 = clean)")
        ax.set_ylabel("collision rate (%)")
        ax.set_title(
            f"Strongest target per model, {checkpoint} checkpoint, {output['scenarios']['n']} paired 10-route "
            f"scenarios, seeds {output['seeds']}"
        )
        ax.title.set_fontsize(9)
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
        ax.grid(alpha=0.3)
        folder = ResultsLayout(results).figures
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, "robustness_epsilon.png")
        fig.tight_layout()
        fig.savefig(path, dpi=120, metadata={"Software": None})
        plt.close(fig)
    return path
