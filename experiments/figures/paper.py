"""The paper's figures, drawn from the results folder alone (``python -m experiments paper --stages figures``).

Every figure is drawn from saved numbers: the run records' curves, ``routes.json``, ``attacks.json``,
and the heat maps from ``heatmaps.json``, which the paper study writes from the SafeDQN-X checkpoint
(:mod:`experiments.jobs.heatmaps`). See :mod:`experiments.figures.common` for why they redraw byte for byte.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from typing import Any

import numpy as np
from freeflight import FreeFlightEnv
from freeflight.rendering import draw_airspace

from experiments.figures import attack_labels, robustness
from experiments.figures.common import matplotlib, plt, read_output
from experiments.jobs.records import ResultsLayout
from sb3_safedqn.evaluation import cross_seed_statistics

METRICS = (
    ("collision_rate", "collision rate", 100),
    ("conflict_rate", "conflict rate", 100),
    ("mean_steps", "average steps", 1),
    ("max_step_rate", "max-step reached", 100),
)
DPI = 110


def _save(fig: Any, results: str, name: str, tight: bool = True) -> str:
    os.makedirs(ResultsLayout(results).figures, exist_ok=True)
    path = os.path.join(ResultsLayout(results).figures, name)
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=DPI, format="png")
    plt.close(fig)
    print(f"wrote {path}")
    return path


def _panels(title: str) -> tuple[Any, np.ndarray]:
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    fig.suptitle(title)
    return fig, axes


def _plot_metric(
    ax: Any, xs: list[float], entries: list[dict[str, Any]], key: str, scale: float, label: str, **style: Any
) -> None:
    values = [scale * e["metrics"][key] for e in entries]
    ax.plot(xs, values, marker="o", label=label, **style)
    if key in ("collision_rate", "conflict_rate", "max_step_rate"):
        low = [scale * e["metrics"]["ci"][key][0] for e in entries]
        high = [scale * e["metrics"]["ci"][key][1] for e in entries]
        ax.fill_between(xs, low, high, alpha=0.15, color=ax.lines[-1].get_color())


def figure_routes(results: str) -> str | None:
    """Figure 4: DQN-X and SafeDQN-X over 3-25 routes (``routes.json``)."""
    data = read_output(results, "routes.json")
    if not data:
        return None
    fig, axes = _panels("Figure 4: DQN-X against SafeDQN-X over the number of routes")
    for model in ("DQN-X", "SafeDQN-X"):
        entries = sorted((d for d in data if d["model"] == model), key=lambda d: d["routes"])
        for ax, (key, name, scale) in zip(axes, METRICS, strict=True):
            _plot_metric(ax, [e["routes"] for e in entries], entries, key, scale, model)
            ax.set_xlabel("routes")
            ax.set_ylabel(name + (" (%)" if scale == 100 else ""))
    axes[0].legend()
    return _save(fig, results, "fig4_routes.png")


def figure_k_curves(results: str) -> str | None:
    """SafeDQN-X's training curves for k = 1..5 nearest intruders (the first seed's runs)."""
    # The paper study's runs only (SafeDQN-X-seed<n>, SafeDQN-X-k<k>-seed<n>), not a study's variants of the model.
    runs = [
        r
        for r in ResultsLayout(results).run_records()
        if r.get("model") == "SafeDQN-X" and re.fullmatch(r"SafeDQN-X(-k\d+)?-seed\d+", r["name"])
    ]
    first_seed = min((r["seed"] for r in runs), default=0)
    runs = [r for r in runs if r["seed"] == first_seed]
    if not runs:
        return None
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    fig.suptitle("SafeDQN-X training curves for k nearest intruders (evaluated on 100 scenarios with 10 routes)")
    for run in sorted(runs, key=lambda r: r.get("k") or 3):
        k = run.get("k") or 3
        steps = [point["timesteps"] for point in run["curve"]]
        for ax, key, name in zip(
            axes, ("success_rate", "collision_rate", "mean_score"), ("success rate", "collision rate", "score"), strict=True
        ):
            ax.plot(steps, [point[key] for point in run["curve"]], marker=".", label=f"k = {k}")
            ax.set_xlabel("training transitions")
            ax.set_ylabel(name)
    axes[0].legend()
    return _save(fig, results, "training_curves_k.png")


def _figure_uniform(results: str, figure: str, x_key: str, x_label: str, filename: str, title: str) -> str | None:
    attacks = [a for a in read_output(results, "attacks.json") if a.get("figure") == figure]
    if not attacks:
        return None
    fig, axes = _panels(title)
    for model, prefix in (("SafeDQN-10", ""), ("SafeDQN-X", "X-")):
        for target, style in (("goal", "-"), ("safety", "--")):
            entries = sorted((a for a in attacks if a["model"] == model and a["target"] == target), key=lambda a: a[x_key])
            for ax, (key, name, scale) in zip(axes, METRICS, strict=True):
                _plot_metric(
                    ax, [e[x_key] for e in entries], entries, key, scale, f"{prefix}{target.capitalize()}", linestyle=style
                )
                ax.set_xlabel(x_label)
                ax.set_ylabel(name + (" (%)" if scale == 100 else ""))
    axes[0].legend()
    return _save(fig, results, filename)


def figure_attack_epsilon(results: str) -> str | None:
    """Uniform attacks at every decision against epsilon."""
    title = "Uniform attacks at every decision, goal- and safety-oriented (X-: SafeDQN-X), against epsilon"
    return _figure_uniform(results, "epsilon", "epsilon", "epsilon", "attack_epsilon.png", title)


def figure_attack_frequency(results: str) -> str | None:
    """Uniform attacks at epsilon 0.03 against the attack frequency."""
    title = "Uniform attacks at epsilon = 0.03, goal- and safety-oriented (X-: SafeDQN-X), against frequency"
    return _figure_uniform(results, "frequency", "value", "attack frequency", "attack_frequency.png", title)


def figure_strategic(results: str) -> list[str]:
    """Strategically-timed against uniform attacks on SafeDQN-X, and ST attacks on the four models."""
    attacks = read_output(results, "attacks.json")
    strategic = [a for a in attacks if a.get("figure") == "st" and a.get("nominal_frequency") is not None]
    if not strategic:
        return []
    uniform = [a for a in attacks if a.get("figure") == "frequency"]
    fig, axes = _panels("Strategically-timed (ST) against uniform attacks on SafeDQN-X, FGSM epsilon = 0.03")
    for target in ("safety", "goal"):
        st = sorted(
            (a for a in strategic if a["model"] == "SafeDQN-X" and a["target"] == target),
            key=lambda a: a["metrics"]["attack_frequency"],
        )
        un = sorted((a for a in uniform if a["model"] == "SafeDQN-X" and a["target"] == target), key=lambda a: a["value"])
        for ax, (key, name, scale) in zip(axes, METRICS, strict=True):
            _plot_metric(ax, [a["metrics"]["attack_frequency"] for a in st], st, key, scale, f"ST {target}")
            _plot_metric(
                ax, [a["metrics"]["attack_frequency"] for a in un], un, key, scale, f"uniform {target}", linestyle="--"
            )
            ax.set_xlabel("attack frequency")
            ax.set_ylabel(name + (" (%)" if scale == 100 else ""))
    axes[0].legend(fontsize=8)
    paths = [_save(fig, results, "st_vs_uniform.png")]

    fig, axes = _panels("ST attacks on the four models (safety head for SafeDQN, total Q for DQN), epsilon = 0.03")
    for model, target in (("DQN-10", "total"), ("DQN-X", "total"), ("SafeDQN-10", "safety"), ("SafeDQN-X", "safety")):
        entries = sorted(
            (a for a in strategic if a["model"] == model and a["target"] == target),
            key=lambda a: a["metrics"]["attack_frequency"],
        )
        for ax, (key, name, scale) in zip(axes, METRICS, strict=True):
            _plot_metric(ax, [a["metrics"]["attack_frequency"] for a in entries], entries, key, scale, model)
            ax.set_xlabel("attack frequency")
            ax.set_ylabel(name + (" (%)" if scale == 100 else ""))
    axes[0].legend(fontsize=8)
    paths.append(_save(fig, results, "st_all_models.png"))
    return paths


def figure_heatmaps(results: str) -> str | None:
    """A safe and a dangerous state of SafeDQN-X and its 3 x 3 action maps (``heatmaps.json``, which
    :mod:`experiments.jobs.heatmaps` finds)."""
    data = read_output(results, "heatmaps.json")
    if not data:
        return None
    env = FreeFlightEnv(**data["env"])
    fig, axes = plt.subplots(2, 4, figsize=(17, 9.0))
    for row, state in enumerate(data["states"]):
        env.reset(seed=state["seed"], options={"n_routes": data["env"]["n_routes"]})
        for action in state["actions"]:
            env.step(action)
        draw_airspace(axes[row, 0], env)
        axes[row, 0].set_title(f"{state['label']}\nV_safety {state['safety_value']:.4f}, threshold {state['threshold']:.4f}")
        for col, (title, key) in enumerate(
            (("overall", "total_probabilities"), ("goal", "goal_probabilities"), ("safety", "safety_probabilities")), start=1
        ):
            ax = axes[row, col]
            image = ax.imshow(np.reshape(state[key], (3, 3)), cmap="viridis")
            fig.colorbar(image, ax=ax, fraction=0.046)
            ax.set_xticks(range(3), ["left", "keep", "right"])
            ax.set_yticks(range(3), ["decelerate", "keep", "accelerate"])
            for action, mark, color, offset in (
                (state["action"], "a", "#b000ff", 0.0),
                (state["goal_action"], "aG", "red", 0.25),
                (state["safety_action"], "aS", "#00c000", -0.25),
            ):
                ax.text(
                    action % 3,
                    action // 3 + offset,
                    mark,
                    ha="center",
                    va="center",
                    color=color,
                    fontsize=12,
                    fontweight="bold",
                )
            ax.set_title(f"{title} action probabilities")
    temperature = data["states"][0]["temperature"]
    fig.text(
        0.5,
        0.005,
        f"Maps: softmax(Q / {temperature:g}) over the 9 actions (rows: speed change, columns: heading change) of the total, "
        "goal and safety Q.  a: the action taken (best total Q among the safe actions);  aG: the goal head's best;  "
        "aS: the safety head's best.\n"
        "V_safety is the safety head's state value, the mean over actions of Q_safety: the expected discounted sum of "
        "safety penalties (collision -1, conflict -0.5 per env step), so 0 at best and negative near traffic. The learned "
        "value can exceed 0 slightly where no penalty is in reach; an action is safe when its Q_safety is at least the "
        "threshold.",
        ha="center",
        va="bottom",
        fontsize=8.5,
        wrap=True,
    )
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return _save(fig, results, "heatmaps.png", tight=False)


def figure_robustness(results: str) -> str | None:
    """The robustness study's collisions against epsilon (``robustness.json``)."""
    data = read_output(results, "robustness.json")
    return robustness.figure_epsilon(data, results) if data else None


def figure_attack_labels(results: str) -> str | None:
    """The goal attack with the paper's label and ours (``attack_labels.json``)."""
    data = read_output(results, "attack_labels.json")
    return attack_labels.figure(data, results) if data else None


#: Every figure, in drawing order.
FIGURES: tuple[Callable[[str], Any], ...] = (
    figure_routes,
    figure_k_curves,
    figure_attack_epsilon,
    figure_attack_frequency,
    figure_strategic,
    figure_heatmaps,
    figure_robustness,
    figure_attack_labels,
)


def figure_learning_curves(results: str, models: tuple[str, ...], filename: str = "learning_curves.png") -> str | None:
    """Validation collisions, conflicts and success against training transitions, one line per seed and
    the mean over seeds with rliable's stratified-bootstrap interval of the IQM (the paper study's runs
    of ``models``: ``<model>-seed<n>``, validated on the same scenarios at the same transitions)."""
    runs = [
        r
        for r in ResultsLayout(results).run_records()
        if r.get("model") in models and r["name"] == f"{r['model']}-seed{r['seed']}"
    ]
    if not runs:
        return None
    keys = (("collision_rate", "collisions"), ("conflict_rate", "conflicts"), ("success_rate", "success"))
    with matplotlib.style.context("default"):
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
        fig.suptitle(
            f"Validation during training ({runs[0]['curve'][0]['episodes']} scenarios per point): "
            "seeds thin, IQM over seeds thick, 95% stratified-bootstrap band"
        )
        for model in models:
            mine = sorted((r for r in runs if r["model"] == model), key=lambda r: r["seed"])
            if not mine:
                continue
            steps = [point["timesteps"] for point in mine[0]["curve"]]
            if any([point["timesteps"] for point in r["curve"]] != steps for r in mine):
                raise ValueError(f"the runs of {model} were validated at different transitions")
            for ax, (key, label) in zip(axes, keys, strict=True):
                values = np.array([[100 * point[key] for point in r["curve"]] for r in mine])
                bands = [
                    cross_seed_statistics({model: {key: values[:, i]}}, [key], reps=500).iqm[model][key]
                    for i in range(len(steps))
                ]
                line = ax.plot(steps, [b.value for b in bands], linewidth=2, label=f"{model} ({len(mine)} seeds)")[0]
                for row in values:
                    ax.plot(steps, row, linewidth=0.6, alpha=0.5, color=line.get_color())
                ax.fill_between(steps, [b.low for b in bands], [b.high for b in bands], alpha=0.15, color=line.get_color())
                ax.set_xlabel("training transitions")
                ax.set_ylabel(f"{label} (%)")
        axes[0].legend()
        return _save(fig, results, filename)


def draw_all(results: str = "results", heatmaps: bool = True) -> list[str]:
    """Draw every figure whose data the results folder holds; return the files written.

    :param results: the results folder.
    :param heatmaps: also draw the heat maps.
    """
    os.makedirs(ResultsLayout(results).figures, exist_ok=True)
    written: list[str] = []
    with matplotlib.style.context("default"):  # the user's matplotlibrc does not change the figures
        for figure in FIGURES:
            if figure is figure_heatmaps and not heatmaps:
                continue
            output = figure(results)
            written += output if isinstance(output, list) else [output] if output else []
    return written
