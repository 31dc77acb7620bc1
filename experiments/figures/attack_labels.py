"""figures/attack_labels.png: the goal attack with the paper's label and with ours, from ``attack_labels.json``."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from experiments.figures.common import plt
from experiments.jobs.records import ResultsLayout

PANELS = (
    ("collision_rate", "collision rate (%)"),
    ("conflict_rate", "conflict rate (%)"),
    ("mean_steps", "env steps to the goal"),
    ("max_step_rate", "max-step rate (%)"),
)


def figure(output: Mapping[str, Any], results: str) -> str:
    """The paper's four panels against epsilon, both labels (``output["labels"]``), every model."""
    with plt.style.context("default"):
        fig, axes = plt.subplots(2, 2, figsize=(9, 6.4))
        for ax, (metric, title) in zip(axes.flat, PANELS, strict=True):
            for model in output["models"]:
                for label, style in zip(output["labels"], ("-", "--"), strict=True):
                    cells = [c for c in output["cells"] if c["model"] == model]
                    x = [c["epsilon"] for c in cells]
                    scale = 1 if metric == "mean_steps" else 100
                    y = [scale * c["comparison"]["models"][label]["pooled"][metric] for c in cells]
                    ax.plot(x, y, style, marker="o", label=f"{model}, {label}")
            ax.set_xlabel("epsilon (FGSM on the goal head, every decision)")
            ax.set_ylabel(title)
            ax.grid(alpha=0.3)
        axes.flat[0].legend(fontsize=7)
        fig.suptitle(
            f"Goal-oriented attack labels, seeds {output['seeds']}, {output['scenarios']['n']} paired scenarios", fontsize=9
        )
        fig.tight_layout()
        folder = ResultsLayout(results).figures
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, "attack_labels.png")
        fig.savefig(path, dpi=120, metadata={"Software": None})
        plt.close(fig)
    return path
