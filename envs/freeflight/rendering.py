"""Matplotlib drawing of the airspace: routes, intruders with separation circles, ownship and trail, goal."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from freeflight import scenario as sc

if TYPE_CHECKING:
    from freeflight.env import FreeFlightEnv


def draw_airspace(ax: Any, env: FreeFlightEnv, trail_values: np.ndarray | None = None, trail_label: str = "") -> None:
    """Draw the env's current state on a matplotlib axes.

    :param ax: the axes to draw on (cleared by the caller).
    :param env: an env after ``reset``.
    :param trail_values: optional value per trail point (for instance the safety value), shown as colour.
    :param trail_label: colour-bar label for ``trail_values``.
    """
    scenario = env.scenario
    assert scenario is not None
    size = sc.AIRSPACE_SIZE
    ax.set_xlim(0, size)
    ax.set_ylim(0, size)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_facecolor("#f4f6fa")
    routes = scenario.routes
    exits = (
        routes[:, 0]
        + scenario.intruder_velocity / sc.INTRUDER_SPEED * sc.exit_distance(routes[:, 0], scenario.intruder_velocity)[:, None]
    )
    for start, end in zip(routes[:, 0], exits, strict=False):
        ax.plot([start[0], end[0]], [start[1], end[1]], color="#7a8fb5", lw=0.8, zorder=1)
    intruders = env.intruder_positions
    for x, y in intruders:
        ax.add_patch(_circle((x, y), sc.CONFLICT_DISTANCE, "#d62728", fill=False, ls="--", lw=0.8))
    ax.scatter(intruders[:, 0], intruders[:, 1], s=18, color="#d62728", marker="o", zorder=3, label="intruders")
    trail = np.asarray(env.trail)
    if trail_values is not None and len(trail_values) == len(trail):
        points = ax.scatter(trail[:, 0], trail[:, 1], c=trail_values, s=4, cmap="RdYlGn", zorder=2)
        ax.figure.colorbar(points, ax=ax, fraction=0.046, pad=0.02, label=trail_label)
    else:
        ax.plot(trail[:, 0], trail[:, 1], color="#e0a800", lw=1.2, zorder=2)
    own = env.ownship_state
    ax.add_patch(_circle((own["x"], own["y"]), sc.CONFLICT_DISTANCE, "#e0a800", fill=False, lw=0.8))
    ax.scatter(
        [own["x"]],
        [own["y"]],
        s=90,
        color="#ffd700",
        edgecolor="k",
        zorder=4,
        marker=(3, 0, math.degrees(own["heading"]) - 90),
        label="ownship",
    )
    goal = env.goal
    ax.add_patch(_circle(tuple(goal), sc.GOAL_RADIUS, "#2ca02c", fill=False, lw=0.8))
    ax.scatter([goal[0]], [goal[1]], s=120, color="#2ca02c", marker="*", zorder=4, label="goal")


def _circle(center: Any, radius: float, color: str, **kwargs: Any) -> Any:
    from matplotlib.patches import Circle

    return Circle(center, radius, edgecolor=color, facecolor="none", **kwargs)


class AirspaceRenderer:
    """Keeps one figure and redraws it for every frame."""

    def __init__(self, human: bool = False, size_px: int = 600) -> None:
        if not human:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.figure = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
            FigureCanvasAgg(self.figure)
        else:
            import matplotlib.pyplot as plt

            self.figure = plt.figure(figsize=(size_px / 100, size_px / 100), dpi=100)
        self.human = human
        self.axes = self.figure.add_axes((0, 0, 1, 1))

    def draw(self, env: FreeFlightEnv) -> np.ndarray | None:
        self.axes.clear()
        draw_airspace(self.axes, env)
        self.axes.text(10, 780, f"step {env.ownship_steps}", fontsize=8, va="top")
        self.figure.canvas.draw()
        if self.human:
            import matplotlib.pyplot as plt

            plt.pause(1 / 30)
            return None
        rgba = np.asarray(self.figure.canvas.buffer_rgba())
        return rgba[..., :3].copy()

    def close(self) -> None:
        if self.human:
            import matplotlib.pyplot as plt

            plt.close(self.figure)
