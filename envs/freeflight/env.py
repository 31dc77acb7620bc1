"""The FreeFlight environment: one free-flight aircraft among en-route traffic (Wang et al., T-ITS)."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from freeflight import scenario as sc
from freeflight.checks import check_action, check_render_mode
from freeflight.core import SingleFlightCore, draw_scenario
from freeflight.rendering import FlightMark, Frame, RendersFrames, RouteMarks
from freeflight.scenario import NRoutes
from freeflight.settings import OBSERVATION_MODES, FreeFlightSettings, Setting

__all__ = ["OBSERVATION_MODES", "FreeFlightEnv"]

_DEFAULTS = FreeFlightSettings()


class FreeFlightEnv(RendersFrames, gym.Env):
    """
    ## Description

    A free-flight aircraft (the *ownship*) must reach a goal in an 800 x 800 px airspace (1 px ~ 30 m)
    while keeping separation from intruders that fly straight en-route airways. This is the
    environment of Wang et al., "Explainable and Safe Reinforcement Learning for Autonomous Air
    Mobility" (IEEE T-ITS), after Yang et al.'s gym-guidance-collision-avoidance, with the reference
    code's faults fixed (zero-mean noise, four spawn corners, per-sample rewards over the action
    repeat, a step limit that truncates).

    Every route carries one intruder at 65/30 px per step; an intruder that leaves the airspace
    re-enters at its route's start. The routes are the first ``n_routes`` of a fixed catalogue of 25
    drawn from ``route_seed`` (``random_routes=True`` draws new ones every episode instead).

    The rules live in :mod:`freeflight.core` and the modules it composes (docs/freeflight.md);
    :class:`~freeflight.FreeFlightVecEnv` plays them for many envs at once, seed for seed the same.

    ## Action Space

    ``Discrete(9)``: ``action = 3 * speed + heading`` with speed in {0: decelerate, 1: keep,
    2: accelerate} (steps of 5/30 px/step, kept within [50/30, 80/30]) and heading in {0: left,
    1: keep, 2: right} (5 degrees; left is counter-clockwise). Reshaping nine per-action values to
    (3, 3) gives rows = speed and columns = heading. The decision is repeated for ``action_repeat``
    env steps. Each env step adds zero-mean Gaussian noise to the speed (sigma 2/30 px/step) and
    heading (sigma 4 degrees), scaled by ``noise``.

    ## Observation Space

    ``Box(low, high, (4 * m + 8,), float32)`` with per-feature bounds (see
    :func:`freeflight.observation.observation_bounds`), or ``(5 * m + 8,)`` with ``neighbour_mask=True``:

    * ``m`` intruders, 4 values each: x / 800, y / 800, (vx + v_max) / (2 v_max), (vy + v_max) / (2 v_max).
      ``"knn"`` (SafeDQN-X, default): the ``k_neighbors`` nearest, sorted by distance (ties by route order); with fewer
      routes than ``k`` the farthest intruder is repeated. ``"global"``: every intruder in route
      order, which needs a fixed ``n_routes``. With ``relative_positions=True`` the intruders' and
      the goal's x, y are relative to the ownship (in [-1, 1]).
    * with ``neighbour_mask=True`` only: ``m`` values in {0, 1}, one per intruder slot: 1 where the slot shows an
      intruder, 0 where it repeats the farthest (fewer routes than ``k``). This is the layout of
      ``sb3_safedqn.common.neighbour_attention.NeighbourAttentionExtractor(n_neighbours=m, neighbour_dim=4)``.
    * ownship: x, y, vx, vy as above, (speed - v_min) / (v_max - v_min) and heading / (2 pi), wrapped.
    * goal: x / 800, y / 800.

    ## Rewards

    Per env step, summed over the action repeat: goal reached +1 (terminates); collision (NMAC,
    distance < 5 px) -1 (terminates; no goal reward that step); conflict (loss of separation,
    distance < 18.5 px) -0.5 per step in conflict; any other step -0.0001. ``progress_reward``
    optionally adds potential-based shaping for progress towards the goal to the goal part. The reward is the total;
    ``info["safety_reward"]`` is the safety part (collision and conflict penalties) and
    ``info["goal_reward"]`` the rest, so ``reward == goal_reward + safety_reward``.

    ## Info

    ``safety_reward``, ``goal_reward``, ``is_collision``, ``is_conflict`` (any step of the repeat in
    conflict; a collision step counts as in conflict), ``is_success``, ``conflict_steps`` and
    ``env_steps`` (within this decision), ``episode_env_steps``, ``goal_distance`` and
    ``intruder_distance`` (px, nearest intruder) and ``n_routes``.

    ## Starting State

    The ownship starts at one of the four corners inset by 50 px, heading for the centre, at a
    uniform speed in [50/30, 80/30]. The goal is uniform in [50, 750]^2. Each intruder starts at a
    uniform point of its route, redrawn if within 37 px of the ownship. ``reset(seed=s)`` fully
    determines the scenario, noise included; ``options={"n_routes": n}`` sets the route count for
    one episode, and the placement keys of :func:`freeflight.scenario.apply_placement`
    (``routes``, ``intruder_positions``, ``ownship_position``, ``ownship_heading``,
    ``ownship_speed``, ``goal``) place aircraft by hand.

    ## Episode End

    Terminated on reaching the goal (within 20 px) or on a collision. Truncated after ``max_steps``
    env steps (1000; 200 decisions with the default repeat of 5). The ownship cannot leave the
    airspace: its position is clipped to [0, 800]^2.

    ## Arguments

    :param n_routes: number of routes, or an inclusive ``(low, high)`` range drawn at each reset.
    :param observation: ``"knn"`` or ``"global"``.
    :param k_neighbors: intruders in a ``"knn"`` observation.
    :param action_repeat: env steps per decision.
    :param max_steps: env steps before truncation.
    :param noise: scale of the speed and heading noise (0 disables it, 1 is the paper's).
    :param goal_reward: reward for reaching the goal.
    :param collision_penalty: safety reward of a collision (<= 0).
    :param conflict_penalty: safety reward of each env step in conflict (<= 0).
    :param step_penalty: goal reward of every other env step.
    :param progress_reward: optional potential-based shaping of the goal part (0, the paper's sparse
        reward, by default): every decision adds ``progress_reward * (d_before - d_after) / 800`` for
        the distance d to the goal, which telescopes over an episode (Ng et al., 1999).
    :param relative_positions: intruder and goal positions relative to the ownship.
    :param route_seed: seed of the 25-route catalogue.
    :param random_routes: draw new routes every episode instead of using the catalogue.
    :param neighbour_mask: follow the intruder block with its mask (1 an intruder, 0 padding), for an attention encoder.
    :param render_mode: ``"rgb_array"`` or ``"human"``.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    # The settings, read-only: each lives in ``self.settings`` (a :class:`~freeflight.settings.FreeFlightSettings`).
    n_routes_range = Setting()
    observation_mode = Setting()
    k_neighbors = Setting()
    action_repeat = Setting()
    max_steps = Setting()
    noise = Setting()
    goal_reward = Setting()
    collision_penalty = Setting()
    conflict_penalty = Setting()
    step_penalty = Setting()
    progress_reward = Setting()
    relative_positions = Setting()
    route_seed = Setting()
    random_routes = Setting()
    neighbour_mask = Setting()
    n_observed = Setting()
    catalogue = Setting()

    def __init__(
        self,
        n_routes: NRoutes = _DEFAULTS.n_routes,
        observation: str = _DEFAULTS.observation,
        k_neighbors: int = _DEFAULTS.k_neighbors,
        action_repeat: int = _DEFAULTS.action_repeat,
        max_steps: int = _DEFAULTS.max_steps,
        noise: float = _DEFAULTS.noise,
        goal_reward: float = _DEFAULTS.goal_reward,
        collision_penalty: float = _DEFAULTS.collision_penalty,
        conflict_penalty: float = _DEFAULTS.conflict_penalty,
        step_penalty: float = _DEFAULTS.step_penalty,
        progress_reward: float = _DEFAULTS.progress_reward,
        relative_positions: bool = _DEFAULTS.relative_positions,
        route_seed: int = _DEFAULTS.route_seed,
        random_routes: bool = _DEFAULTS.random_routes,
        neighbour_mask: bool = _DEFAULTS.neighbour_mask,
        render_mode: str | None = None,
    ) -> None:
        self.settings = FreeFlightSettings(
            n_routes=n_routes, observation=observation, k_neighbors=k_neighbors, action_repeat=action_repeat,
            max_steps=max_steps, noise=noise, goal_reward=goal_reward, collision_penalty=collision_penalty,
            conflict_penalty=conflict_penalty, step_penalty=step_penalty, progress_reward=progress_reward,
            relative_positions=relative_positions, route_seed=route_seed, random_routes=random_routes,
            neighbour_mask=neighbour_mask,
        )  # fmt: skip
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        low, high = self.settings.observation_bounds()
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Discrete(sc.N_ACTIONS)
        self._core = SingleFlightCore(self.settings)
        self._episode_over = True  # no episode yet

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)  # Gymnasium checks the seed (gymnasium.error.Error), as for every env
        self._core.load(draw_scenario(self.settings, self.np_random, options))
        self._episode_over = False
        return self._core.observe(), self._core.reset_info()

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._episode_over:  # True before the first reset too
            if self.scenario is None:
                raise RuntimeError("call reset() before step()")
            raise RuntimeError("the episode has ended (terminated or truncated); call reset() before step()")
        core = self._core
        result = core.step(check_action(action, sc.N_ACTIONS))
        terminated, truncated = result.terminated, result.truncated
        self._episode_over = terminated or truncated
        reward = result.goal_part + result.safety_part
        if self.render_mode == "human":
            self.render()
        return core.observe(), reward, terminated, truncated, core.info(result)

    # ------------------------------------------------------------------ state for rendering and explanation
    @property
    def scenario(self) -> sc.Scenario | None:
        """The scenario of the current episode (None before the first reset)."""
        return self._core.scenario

    @property
    def trail(self) -> list[tuple[float, float]]:
        """The ownship's position (px) after every env step of the episode, the start first."""
        return self._core.trail

    @property
    def ownship_state(self) -> dict[str, float]:
        """The ownship's x, y (px), speed (px/step) and heading (radians)."""
        self._require_reset("ownship_state")
        return self._core.aircraft.state()

    @property
    def intruder_positions(self) -> np.ndarray:
        """(n, 2) intruder positions in px."""
        self._require_reset("intruder_positions")
        return self._core.intruder_positions()

    @property
    def ownship_steps(self) -> int:
        """Env steps taken in this episode."""
        return self._core.aircraft.t

    @property
    def goal(self) -> np.ndarray:
        self._require_reset("goal")
        return self._core.aircraft.goal()

    def _require_reset(self, name: str) -> None:
        if self.scenario is None:  # an AttributeError, so that hasattr stays an honest yes/no
            raise AttributeError(f"{name} is the state of an episode; call reset() first")

    def frame(self) -> Frame:
        """What the renderer draws of the current state: the routes and intruders, the ownship with its trail and goal."""
        scenario = self.scenario
        if scenario is None:
            raise RuntimeError("call reset() before render()")
        own = self.ownship_state
        ownship = FlightMark(own["x"], own["y"], own["heading"], self.goal, np.asarray(self.trail), alive=True)
        routes = RouteMarks(scenario.routes, scenario.intruder_velocity, self.intruder_positions)
        return Frame(routes, [ownship], caption=f"step {self.ownship_steps}", multi_agent=False)
