"""figures/reward_design_success.png: the reward-design study's success per design, from ``reward_design.json``."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

from experiments.figures.common import plt
from experiments.jobs.records import CHECKPOINTS, ResultsLayout


def figure_success(output: Mapping[str, Any], results: str, models: Sequence[str], filename: str) -> str | None:
    """figures/reward_design_success.png: success per design, both models, one dot per seed and the IQM with its
    interval, one panel per checkpoint (from reward_design.json), ``models`` side by side."""
    designs = list(output["comparisons"])
    if not designs:
        return None
    with plt.style.context("default"):
        fig, axes = plt.subplots(1, len(CHECKPOINTS), figsize=(11, 3.8), sharey=True)
        colours = {model: plt.get_cmap("tab10")(i) for i, model in enumerate(models)}
        for ax, checkpoint in zip(axes, CHECKPOINTS, strict=True):
            for offset, model in zip((-0.15, 0.15), models, strict=True):
                for x, design in enumerate(designs):
                    entry = output["comparisons"][design].get(checkpoint, {}).get("models", {}).get(model)
                    if entry is None:
                        continue
                    seeds = [100 * v for v in entry["per_seed"]["success_rate"]]
                    ax.scatter([x + offset] * len(seeds), seeds, s=14, alpha=0.6, color=colours[model])
                    iqm = entry["iqm"]["success_rate"]
                    ax.errorbar(
                        [x + offset],
                        [100 * iqm["point"]],
                        yerr=[[100 * (iqm["point"] - iqm["low"])], [100 * (iqm["high"] - iqm["point"])]],
                        marker="_",
                        markersize=14,
                        capsize=3,
                        color=colours[model],
                        label=model if x == 0 else None,
                    )
            ax.set_xticks(range(len(designs)), designs)
            ax.set_title(f"{checkpoint} checkpoint")
            ax.set_xlabel("training reward")
            ax.grid(alpha=0.3, axis="y")
        axes[0].set_ylabel("success rate (%), the env's reward")
        axes[0].legend(fontsize=8)
        fig.suptitle(
            f"Success per reward design: seeds {output['seeds']} (dots), IQM [95% stratified bootstrap]; "
            f"{output['scenarios']['n']} paired scenarios",
            fontsize=9,
        )
        folder = ResultsLayout(results).figures
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, filename)
        fig.tight_layout()
        fig.savefig(path, dpi=120, metadata={"Software": None})
        plt.close(fig)
    return path
