"""The paper's figures, drawn from the results that examples/reproduce_paper.py saves.

python examples/paper_figures.py [results]      # or: python examples/reproduce_paper.py --figures-only
"""

from __future__ import annotations

import glob
import json
import os
import sys
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

METRICS = (
    ("collision_rate", "collision rate", 100),
    ("conflict_rate", "conflict rate", 100),
    ("mean_steps", "average steps", 1),
    ("max_step_rate", "max-step reached", 100),
)


def _save(fig: Any, results: str, name: str) -> None:
    path = os.path.join(results, "figures", name)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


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


def figure_routes(results: str) -> None:
    path = os.path.join(results, "routes.json")
    if not os.path.exists(path):
        return
    with open(path) as f:
        data = json.load(f)
    fig, axes = _panels("Figure 4: DQN-X against SafeDQN-X over the number of routes")
    for model in ("DQN-X", "SafeDQN-X"):
        entries = sorted((d for d in data if d["model"] == model), key=lambda d: d["routes"])
        for ax, (key, name, scale) in zip(axes, METRICS, strict=True):
            _plot_metric(ax, [e["routes"] for e in entries], entries, key, scale, model)
            ax.set_xlabel("routes")
            ax.set_ylabel(name + (" (%)" if scale == 100 else ""))
    axes[0].legend()
    _save(fig, results, "fig4_routes.png")


def figure_k_curves(results: str) -> None:
    runs = []
    for path in glob.glob(os.path.join(results, "runs", "SafeDQN-X*-seed*.json")):
        with open(path) as f:
            runs.append(json.load(f))
    first_seed = min((r["seed"] for r in runs), default=0)
    runs = [r for r in runs if r["seed"] == first_seed]
    if not runs:
        return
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
    _save(fig, results, "training_curves_k.png")


def _attacks(results: str) -> list[dict[str, Any]]:
    path = os.path.join(results, "attacks.json")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return json.load(f)


def figure_uniform(results: str, figure: str, x_key: str, x_label: str, filename: str, title: str) -> None:
    attacks = [a for a in _attacks(results) if a.get("figure") == figure]
    if not attacks:
        return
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
    _save(fig, results, filename)


def figure_strategic(results: str) -> None:
    attacks = _attacks(results)
    strategic = [a for a in attacks if a.get("figure") == "st" and a.get("nominal_frequency") is not None]
    if not strategic:
        return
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
    _save(fig, results, "st_vs_uniform.png")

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
    _save(fig, results, "st_all_models.png")


def figure_heatmaps(results: str) -> None:
    """A safe and a dangerous state of SafeDQN-X, chosen by its safety value, with the 3 x 3 action maps."""
    import reproduce_paper as rp
    from freeflight import FreeFlightEnv
    from freeflight.rendering import draw_airspace

    runs = sorted(glob.glob(os.path.join(results, "checkpoints", "SafeDQN-X-seed*.selected.zip")))
    if not runs:
        return
    name = os.path.basename(runs[0]).replace(".selected.zip", "")
    model = rp.load_model(name, "SafeDQN", results)
    kwargs = rp.env_kwargs({**rp.MODELS["SafeDQN-X"], "n_routes": 10}, train=False)
    visited = []  # (safety value, scenario seed, decision index)
    env = FreeFlightEnv(**kwargs)
    for seed, options in rp.freeflight.paired_scenarios(30, 10, 600_000):
        obs, _ = env.reset(seed=seed, options=options)
        for decision in range(200):
            explanation = model.explain(obs)
            goal_distance = np.hypot(env.ownship_state["x"] - env.goal[0], env.ownship_state["y"] - env.goal[1])
            if decision >= 5 and goal_distance > 80:  # mid-flight states: not the start, not the final approach
                visited.append((explanation.safety_value, seed, decision))
            obs, _, terminated, truncated, _ = env.step(explanation.action)
            if terminated or truncated:
                break
    visited.sort()
    chosen = [("safe state", visited[-1]), ("dangerous state", visited[0])]
    fig, axes = plt.subplots(2, 4, figsize=(17, 8.4))
    for row, (label, (_, seed, decision)) in enumerate(chosen):
        obs, _ = env.reset(seed=seed, options={"n_routes": 10})
        for _ in range(decision):
            obs, *_ = env.step(model.explain(obs).action)
        e = model.explain(obs)
        draw_airspace(axes[row, 0], env)
        axes[row, 0].set_title(f"{label}: safety value {e.safety_value:.4f}")
        for col, (title, probabilities) in enumerate(
            (("overall", e.total_probabilities), ("goal", e.goal_probabilities), ("safety", e.safety_probabilities)), start=1
        ):
            ax = axes[row, col]
            grid = probabilities.reshape(3, 3)
            image = ax.imshow(grid, cmap="viridis")
            fig.colorbar(image, ax=ax, fraction=0.046)
            ax.set_xticks(range(3), ["left", "keep", "right"])
            ax.set_yticks(range(3), ["decelerate", "keep", "accelerate"])
            for action, mark, color in (
                (e.action, "a", "#b000ff"),
                (e.goal_action, "aG", "red"),
                (e.safety_action, "aS", "#00c000"),
            ):
                ax.text(
                    action % 3,
                    action // 3 + (0.0 if mark == "a" else 0.25 if mark == "aG" else -0.25),
                    mark,
                    ha="center",
                    va="center",
                    color=color,
                    fontsize=12,
                    fontweight="bold",
                )
            ax.set_title(f"{title} action probabilities")
    _save(fig, results, "heatmaps.png")


def draw_all(results: str = "results") -> None:
    os.makedirs(os.path.join(results, "figures"), exist_ok=True)
    figure_routes(results)
    figure_k_curves(results)
    figure_uniform(
        results,
        "epsilon",
        "epsilon",
        "epsilon",
        "attack_epsilon.png",
        "Uniform attacks at every decision, goal- and safety-oriented (X-: SafeDQN-X), against epsilon",
    )
    figure_uniform(
        results,
        "frequency",
        "value",
        "attack frequency",
        "attack_frequency.png",
        "Uniform attacks at epsilon = 0.03, goal- and safety-oriented (X-: SafeDQN-X), against frequency",
    )
    figure_strategic(results)
    figure_heatmaps(results)


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    draw_all(sys.argv[1] if len(sys.argv) > 1 else "results")
