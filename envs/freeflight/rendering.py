"""Matplotlib drawing of an airspace from a plain :class:`Frame`: routes, intruders with separation
circles, and the controlled aircraft with their trails and goals (one ownship, or every aircraft of a
multi-agent airspace). Each env builds its own frame (``env.frame()``); this module imports no env.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import gymnasium as gym
import numpy as np

from freeflight import scenario as sc

if TYPE_CHECKING:  # matplotlib is imported when a frame is first drawn
    from matplotlib.backends.backend_agg import FigureCanvasAgg


@dataclass(frozen=True)
class RouteMarks:
    """The route traffic of a frame.

    :param routes: (r, 2, 2) each route's start and end (px).
    :param velocity: (r, 2) each route's intruder velocity (px/step): a route is drawn up to where its
        intruder leaves the airspace.
    :param intruders: (r, 2) the intruders' positions (px).
    """

    routes: np.ndarray
    velocity: np.ndarray
    intruders: np.ndarray


@dataclass(frozen=True)
class FlightMark:
    """One controlled aircraft of a frame.

    :param x: position (px).
    :param y: position (px).
    :param heading: radians, counter-clockwise from +x.
    :param goal: (2,) its goal (px).
    :param trail: (n, 2) its positions (px) after every env step it flew, its start first.
    :param alive: in the air (False: landed where it is, at its goal, in an NMAC or at the step limit).
    """

    x: float
    y: float
    heading: float
    goal: np.ndarray
    trail: np.ndarray
    alive: bool = True


@dataclass(frozen=True)
class Frame:
    """Everything the renderer draws of one moment of an airspace.

    :param routes: the route traffic.
    :param aircraft: the controlled aircraft: one ownship, or every aircraft of a multi-agent airspace.
    :param caption: the text at the top left of a rendered frame.
    :param multi_agent: draw every aircraft in its own colour with its number (True), or one ownship with
        its goal circle (False).
    """

    routes: RouteMarks
    aircraft: list[FlightMark]
    caption: str = ""
    multi_agent: bool = False


class HasFrame(Protocol):
    """An env that can say what to draw (:class:`~freeflight.FreeFlightEnv`, ``freeflight.parallel_env``)."""

    def frame(self) -> Frame: ...


TrailValues = np.ndarray | Sequence[np.ndarray]


def draw_frame(
    ax: Any, frame: Frame, trail_values: TrailValues | None = None, trail_label: str = "", legend: bool = True
) -> None:
    """Draw ``frame`` on a matplotlib axes (cleared by the caller).

    :param ax: the axes to draw on.
    :param frame: what to draw.
    :param trail_values: optional values along the trails, shown as colour (for instance the safety value):
        one value per trail point of the ownship, or, for a multi-agent frame, one such array per aircraft.
    :raises ValueError: for trail values that do not match the trails.
    :param trail_label: colour-bar label for ``trail_values``.
    :param legend: draw the key of the markers and the scale (:func:`draw_key`).
    """
    _draw_background(ax)
    _draw_routes(ax, frame.routes)
    if frame.multi_agent:
        if trail_values is not None:
            lengths = [len(values) for values in trail_values]
            if lengths != [len(aircraft.trail) for aircraft in frame.aircraft]:
                raise ValueError(
                    f"trail_values must hold one value per trail point of each aircraft "
                    f"({[len(aircraft.trail) for aircraft in frame.aircraft]}), got lengths {lengths}"
                )
        _draw_fleet(ax, frame.aircraft, trail_values, trail_label)
    else:
        (ownship,) = frame.aircraft
        values = None if trail_values is None else np.asarray(trail_values, dtype=float)
        if values is not None and values.shape != (len(ownship.trail),):
            raise ValueError(
                f"trail_values must hold one value per trail point ({len(ownship.trail)}), got shape {values.shape}"
            )
        _draw_ownship(ax, ownship, values, trail_label)
    if legend:
        draw_key(ax, multi_agent=frame.multi_agent)


def draw_airspace(
    ax: Any, env: HasFrame, trail_values: np.ndarray | None = None, trail_label: str = "", legend: bool = True
) -> None:
    """Draw a single env's current state (:func:`draw_frame` of ``env.frame()``).

    :param ax: the axes to draw on (cleared by the caller).
    :param env: a :class:`~freeflight.FreeFlightEnv` after ``reset``.
    :param trail_values: optional value per trail point (for instance the safety value), shown as colour.
    :param trail_label: colour-bar label for ``trail_values``.
    :param legend: draw the key of the markers and the scale (:func:`draw_key`).
    """
    draw_frame(ax, _frame_of(env), trail_values, trail_label, legend)


def draw_flights(
    ax: Any, env: HasFrame, trail_values: Sequence[np.ndarray] | None = None, trail_label: str = "", legend: bool = True
) -> None:
    """Draw a multi-agent env's current state (:func:`draw_frame` of ``env.frame()``): routes and intruders,
    and every controlled aircraft with its trail, its goal and (while it flies) its separation circle.

    :param ax: the axes to draw on (cleared by the caller).
    :param env: a :class:`~freeflight.multi_agent.FreeFlightParallelEnv` after ``reset``.
    :param trail_values: optional values along each aircraft's trail (one array per aircraft, one
        value per trail point, for instance the safety value), shown on one colour scale.
    :param trail_label: colour-bar label for ``trail_values``.
    :param legend: draw the key of the markers and the scale (:func:`draw_key`).
    """
    draw_frame(ax, _frame_of(env), trail_values, trail_label, legend)


def _frame_of(env: HasFrame) -> Frame:
    frame = getattr(env, "frame", None)
    if not callable(frame):
        raise TypeError(f"env must be a FreeFlight env (one with frame()), got {env!r}")
    return frame()


def draw_key(ax: Any, multi_agent: bool) -> None:
    """A compact legend of the markers and a scale bar with the separation distances (1 px ~ 30 m)."""
    from matplotlib.lines import Line2D

    own = "aircraft (trail, * its goal, x landed)" if multi_agent else "ownship and trail"
    handles = [
        Line2D([], [], color="#e0a800" if not multi_agent else "#555555", marker=(3, 0, 0), markeredgecolor="k", lw=1.2,
               label=own),
        Line2D([], [], color="#7a8fb5", marker="o", markerfacecolor="#d62728", markeredgecolor="#d62728", markersize=4,
               lw=0.8, label="route and intruder"),
        Line2D([], [], color="#d62728", ls="--", lw=0.8, label=f"conflict circle ({sc.CONFLICT_DISTANCE:g} px)"),
    ]  # fmt: skip
    if not multi_agent:
        handles.insert(1, Line2D([], [], color="#2ca02c", marker="*", markersize=9, lw=0,
                                 label=f"goal ({sc.GOAL_RADIUS:g} px radius)"))  # fmt: skip
    ax.legend(handles=handles, loc="lower left", fontsize=6, framealpha=0.85, handlelength=1.6, borderpad=0.3)
    # Scale bar, bottom right: 100 px and the NMAC distance.
    size = sc.AIRSPACE_SIZE
    x1, y0 = size - 12, 16
    ax.plot([x1 - 100, x1], [y0, y0], color="k", lw=1.2, zorder=6)
    ax.text(x1, y0 + 8, f"100 px = 3 km; NMAC < {sc.NMAC_DISTANCE:g} px", ha="right", va="bottom", fontsize=6, zorder=6)


def _draw_background(ax: Any) -> None:
    size = sc.AIRSPACE_SIZE
    ax.set_xlim(0, size)
    ax.set_ylim(0, size)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_facecolor("#f4f6fa")


def _draw_routes(ax: Any, marks: RouteMarks) -> None:
    """The routes up to where their intruders leave the airspace, and the intruders with their separation circles."""
    routes, velocity, intruders = marks.routes, marks.velocity, marks.intruders
    exits = routes[:, 0] + velocity / sc.INTRUDER_SPEED * sc.exit_distance(routes[:, 0], velocity)[:, None]
    for start, end in zip(routes[:, 0], exits, strict=False):
        ax.plot([start[0], end[0]], [start[1], end[1]], color="#7a8fb5", lw=0.8, zorder=1)
    for x, y in intruders:
        ax.add_patch(_circle((x, y), sc.CONFLICT_DISTANCE, "#d62728", fill=False, ls="--", lw=0.8))
    ax.scatter(intruders[:, 0], intruders[:, 1], s=18, color="#d62728", marker="o", zorder=3, label="intruders")


def _draw_ownship(ax: Any, own: FlightMark, trail_values: np.ndarray | None, trail_label: str) -> None:
    trail = own.trail
    if trail_values is not None:
        points = ax.scatter(trail[:, 0], trail[:, 1], c=trail_values, s=4, cmap="RdYlGn", zorder=2)
        ax.figure.colorbar(points, ax=ax, fraction=0.046, pad=0.02, label=trail_label)
    else:
        ax.plot(trail[:, 0], trail[:, 1], color="#e0a800", lw=1.2, zorder=2)
    ax.add_patch(_circle((own.x, own.y), sc.CONFLICT_DISTANCE, "#e0a800", fill=False, lw=0.8))
    ax.scatter([own.x], [own.y], s=90, color="#ffd700", edgecolor="k", zorder=4,
               marker=(3, 0, math.degrees(own.heading) - 90), label="ownship")  # fmt: skip
    goal = own.goal
    ax.add_patch(_circle(tuple(goal), sc.GOAL_RADIUS, "#2ca02c", fill=False, lw=0.8))
    ax.scatter([goal[0]], [goal[1]], s=120, color="#2ca02c", marker="*", zorder=4, label="goal")


def _draw_fleet(ax: Any, fleet: list[FlightMark], trail_values: TrailValues | None, trail_label: str) -> None:
    colours = _aircraft_colours(len(fleet))
    points = None
    low, high = 0.0, 1.0
    if trail_values is not None:
        values = [np.asarray(v, dtype=float) for v in trail_values]
        finite = np.concatenate([v[np.isfinite(v)] for v in values] + [np.zeros(0)])
        low, high = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 1.0)
    for i, aircraft in enumerate(fleet):
        trail, colour = aircraft.trail.reshape(-1, 2), colours[i]
        if trail_values is not None:
            ax.plot(trail[:, 0], trail[:, 1], color=colour, lw=0.6, alpha=0.5, zorder=2)
            points = ax.scatter(trail[:, 0], trail[:, 1], c=trail_values[i], s=5, cmap="RdYlGn", vmin=low, vmax=high, zorder=2)
        else:
            ax.plot(trail[:, 0], trail[:, 1], color=colour, lw=1.2, zorder=2)
        goal = aircraft.goal
        ax.plot([trail[-1, 0], goal[0]], [trail[-1, 1], goal[1]], color=colour, lw=0.5, ls=":", zorder=1)
        ax.scatter([goal[0]], [goal[1]], s=70, color=colour, edgecolor="k", linewidths=0.4, marker="*", zorder=4)
        if aircraft.alive:
            ax.add_patch(_circle((aircraft.x, aircraft.y), sc.CONFLICT_DISTANCE, colour, fill=False, lw=0.8))
        marker = (3, 0, math.degrees(aircraft.heading) - 90)
        if aircraft.alive:
            ax.scatter([aircraft.x], [aircraft.y], s=60, color=colour, edgecolor="k", zorder=5, marker=marker)
        else:  # landed (goal, NMAC or step limit) where it stopped
            ax.scatter([aircraft.x], [aircraft.y], s=25, color=colour, zorder=5, marker="x")
        ax.annotate(str(i), (trail[0, 0], trail[0, 1]), fontsize=6, ha="center", va="center", zorder=6)
    if points is not None:
        ax.figure.colorbar(points, ax=ax, fraction=0.046, pad=0.02, label=trail_label)


def _aircraft_colours(n: int) -> list[Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _circle(center: Any, radius: float, color: str | Any, **kwargs: Any) -> Any:
    from matplotlib.patches import Circle

    return Circle(center, radius, edgecolor=color, facecolor="none", **kwargs)


class AirspaceRenderer:
    """Keeps one figure and redraws it for every frame.

    :param human: draw in a matplotlib window instead of returning RGB frames.
    :param size_px: frame size.
    """

    def __init__(self, human: bool = False, size_px: int = 600) -> None:
        self._canvas: FigureCanvasAgg | None = None
        if not human:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.figure = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
            self._canvas = FigureCanvasAgg(self.figure)
        else:
            import matplotlib.pyplot as plt

            self.figure = plt.figure(figsize=(size_px / 100, size_px / 100), dpi=100)
        self.human = human
        self.axes = self.figure.add_axes((0, 0, 1, 1))

    def draw(self, frame: Frame) -> np.ndarray | None:
        """Draw ``frame`` with its caption: an RGB array (size_px, size_px, 3), or None in a window."""
        self.axes.clear()
        draw_frame(self.axes, frame)
        self.axes.text(10, 780, frame.caption, fontsize=8, va="top")
        self.figure.canvas.draw()
        if self.human:
            import matplotlib.pyplot as plt

            plt.pause(1 / 30)
            return None
        assert self._canvas is not None  # not human: an Agg canvas
        rgba = np.asarray(self._canvas.buffer_rgba())
        return rgba[..., :3].copy()

    def close(self) -> None:
        if self.human:
            import matplotlib.pyplot as plt

            plt.close(self.figure)


class RendersFrames:
    """``render()`` and ``close()`` of an env that says what to draw (``frame()``) and has a ``render_mode``:
    ``"rgb_array"`` returns frames from one :class:`AirspaceRenderer`, ``"human"`` draws them in a window."""

    render_mode: str | None
    _renderer: AirspaceRenderer | None = None

    def frame(self) -> Frame:
        raise NotImplementedError

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human' to the env")
            return None
        frame = self.frame()
        if self._renderer is None:
            self._renderer = AirspaceRenderer(human=self.render_mode == "human")
        return self._renderer.draw(frame)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
