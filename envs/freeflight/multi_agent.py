"""Multi-agent FreeFlight as a PettingZoo ``ParallelEnv``: every aircraft an agent (``freeflight.parallel_env``)."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from freeflight import scenario as sc
from freeflight.checks import check_action, check_render_mode
from freeflight.multi_agent_core import MultiAgentCore
from freeflight.multi_agent_scenario import (
    AirspaceScenario,
    MultiAgentSettings,
    check_multi_agent_options,
    draw_airspace_scenario,
)
from freeflight.rendering import FlightMark, Frame, RendersFrames, RouteMarks

AGENT_PREFIX = "aircraft_"


class FreeFlightParallelEnv(RendersFrames, ParallelEnv):
    """
    ## Description

    ``n_aircraft`` controlled aircraft share an 800 x 800 px airspace (1 px ~ 30 m), each flying from
    its start to its goal while keeping separation from the others and from optional route traffic
    (the single env's non-cooperative intruders). Every aircraft is an agent, ``"aircraft_0"`` ...,
    with the single env's dynamics, actions, action repeat, rewards and observation layout: the rules
    are FreeFlight's one core (:mod:`freeflight.multi_agent_core`, docs/multi_agent.md).

    ## Action Space

    Per agent ``Discrete(9)``, as :class:`~freeflight.FreeFlightEnv`: ``action = 3 * speed + heading``.
    Each decision is repeated for ``action_repeat`` env steps.

    ## Observation Space

    Per agent the single env's ``"knn"`` layout, ``Box(low, high, (4k + 8,), float32)``: the ``k`` nearest
    other aircraft, controlled or route intruders, sorted by distance (ties: controlled aircraft in
    agent order, then routes), then the agent's own x, y, vx, vy, speed and heading, then its goal.
    With fewer than ``k`` others the farthest is repeated; an agent alone in the airspace sees a
    stationary phantom at the corner farthest from it in every slot.

    With ``neighbour_mask=True`` (the attention observation), ``Box(low, high, (5k + 8,), float32)``: after the
    ``k`` slots, one value per slot in {0, 1}, 1 where the slot shows another aircraft and 0 where it pads
    (fewer others than ``k`` in the air; all 0 for an agent alone), then the own features. It is the layout of
    ``sb3_safedqn.common.neighbour_attention.NeighbourAttentionExtractor(n_neighbours=k, neighbour_dim=4)``.

    ## Rewards

    Per agent, the reward-split protocol of the single env: the reward is the total; ``infos[agent]``
    holds ``safety_reward`` (collision -1, conflict -0.5 per env step) and ``goal_reward`` (+1 at
    the goal, -0.0001 per other env step, optional progress shaping), so
    ``reward == goal_reward + safety_reward``. A conflict or NMAC between two controlled aircraft
    counts for both.

    ## Info

    ``infos[agent]`` has the single env's keys (:data:`freeflight.info.INFO_KEYS`): ``safety_reward``,
    ``goal_reward``, ``is_collision``, ``is_conflict``, ``is_success``, ``conflict_steps``, ``env_steps``,
    ``episode_env_steps``, ``goal_distance``, ``intruder_distance`` (to the nearest other aircraft,
    controlled or not) and ``n_routes``.

    ## Starting State

    Each flight is drawn as a route is: its start on one side of the [50, 750]^2 square, its goal on
    another side, at least 300 px apart, every start at least 37 px from the others; a uniform speed
    in [50/30, 80/30]; heading straight for the goal. Route intruders start as in the single env,
    kept 37 px clear of every start. ``reset(seed=a)`` fully determines the scenario, noise included;
    options: ``n_routes``, and ``starts``, ``goals`` ((n, 2) px), ``speeds``, ``headings`` ((n,)) to
    place the aircraft by hand. Unknown options are ignored with a warning, as PettingZoo's API test expects.

    ## Episode End

    An agent terminates when it reaches its goal (within 20 px); both aircraft of an NMAC (below 5 px)
    terminate; an aircraft that collides with a route intruder terminates. A finished aircraft leaves
    the airspace at that env step. Every agent still flying is truncated after ``max_steps`` env steps.

    ## Arguments

    :param n_aircraft: controlled aircraft (agents).
    :param n_routes: route intruders (0: none), or an inclusive ``(low, high)`` range drawn at each reset.
    :param render_mode: ``"rgb_array"`` or ``"human"``.
    :param kwargs: the single env's other settings (:class:`~freeflight.FreeFlightEnv`: ``k_neighbors``,
        ``neighbour_mask``, ...); ``observation`` must be ``"knn"``.
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "name": "freeflight_multi_agent_v0", "render_fps": 10}

    def __init__(self, n_aircraft: int = 10, n_routes: int | tuple[int, int] = 0, render_mode: str | None = None,
                 **kwargs: Any) -> None:  # fmt: skip
        self.settings = MultiAgentSettings.from_kwargs(n_aircraft=n_aircraft, n_routes=n_routes, **kwargs)
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        n = self.settings.n_aircraft
        self.possible_agents = [f"{AGENT_PREFIX}{i}" for i in range(n)]
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        low, high = self.settings.observation_bounds()
        self._observation_spaces = {agent: spaces.Box(low, high, dtype=np.float32) for agent in self.possible_agents}
        self._action_spaces = {agent: spaces.Discrete(sc.N_ACTIONS) for agent in self.possible_agents}
        self.agents: list[str] = []
        self.np_random: np.random.Generator | None = None
        self._core = MultiAgentCore(self.settings, 1, keep_trails=True)
        self._loaded = False

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_spaces[self._checked_agent(agent)]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_spaces[self._checked_agent(agent)]

    def _checked_agent(self, agent: Any) -> str:
        if not isinstance(agent, str) or agent not in self._index:
            raise KeyError(f"unknown agent {agent!r}; the agents are {self.possible_agents}")
        return agent

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        if seed is not None or self.np_random is None:
            self.np_random, _ = seeding.np_random(seed)  # Gymnasium checks the seed, as for its own envs
        options = check_multi_agent_options(options, unknown="warn")
        core = self._core
        core.load_airspace(0, draw_airspace_scenario(self.settings, self.np_random, options))
        core.measure()
        self._loaded = True
        self.agents = list(self.possible_agents)
        obs = core.observe()
        if self.render_mode == "human":
            self.render()
        return (
            {agent: obs[i] for i, agent in enumerate(self.agents)},
            {agent: core.reset_info(i) for i, agent in enumerate(self.agents)},
        )

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self._loaded:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("every agent has finished; call reset() before step()")
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict of agent -> action, got {type(actions).__name__}")
        missing, extra = sorted(set(self.agents) - set(actions)), sorted(set(actions) - set(self.agents))
        if missing or extra:
            raise ValueError(
                f"actions must name exactly the agents still flying {self.agents}; missing {missing}, not flying {extra}"
            )
        core = self._core
        chosen = np.full(core.n_rows, 4, dtype=np.int64)  # the finished aircraft fly no env step
        for agent, action in actions.items():
            chosen[self._index[agent]] = check_action(action, sc.N_ACTIONS)
        flying = core.alive.copy()
        result = core.step(chosen)
        ended = (result.terminated | result.truncated) & flying
        infos = core.infos(result)
        if ended.any():
            core.land(ended)
            core.measure()
        obs = core.observe()
        if ended.any():
            # What a finished aircraft saw at its last env step, as the VecEnv's terminal observation.
            obs[ended] = core.final_observations(np.flatnonzero(ended))
        agents = self.agents
        indices = [self._index[agent] for agent in agents]
        rewards = (result.goal_part + result.safety_part).tolist()
        terminated, truncated = result.terminated.tolist(), result.truncated.tolist()
        self.agents = [agent for agent, i in zip(agents, indices, strict=True) if not ended[i]]
        if self.render_mode == "human":
            self.render()
        return (
            {agent: obs[i] for agent, i in zip(agents, indices, strict=True)},
            {agent: rewards[i] for agent, i in zip(agents, indices, strict=True)},
            {agent: terminated[i] for agent, i in zip(agents, indices, strict=True)},
            {agent: truncated[i] for agent, i in zip(agents, indices, strict=True)},
            {agent: infos[i] for agent, i in zip(agents, indices, strict=True)},
        )

    # ------------------------------------------------------------------ state for rendering and analysis
    @property
    def scenario(self) -> AirspaceScenario | None:
        """The scenario of the current episode (None before the first reset)."""
        return self._core.airspace_scenarios[0]

    def _require_reset(self, name: str) -> None:
        if not self._loaded:
            raise AttributeError(f"{name} is the state of an episode; call reset() first")

    @property
    def aircraft_positions(self) -> np.ndarray:
        """(n, 2) positions of every controlled aircraft in px (a finished one where it stopped)."""
        self._require_reset("aircraft_positions")
        return self._core.aircraft_positions(0)

    @property
    def aircraft_states(self) -> list[dict[str, Any]]:
        """Each aircraft's x, y (px), speed (px/step), heading (radians), goal, env steps and whether it is in the air."""
        self._require_reset("aircraft_states")
        return [self._core.describe(i) for i in range(self._core.n_rows)]

    @property
    def intruder_positions(self) -> np.ndarray:
        """(r, 2) route intruder positions in px."""
        self._require_reset("intruder_positions")
        return self._core.intruder_positions(0)

    @property
    def trails(self) -> list[list[tuple[float, float]]]:
        """Each aircraft's position (px) after every env step it flew, its start first."""
        return self._core.trails

    @property
    def env_steps(self) -> int:
        """Env steps since the reset (while any aircraft flies)."""
        return int(self._core.airspace_t[0])

    @property
    def largest_cluster(self) -> int:
        """The most controlled aircraft in one connected group of pairwise losses of separation at any env step so far."""
        return max(1, int(self._core.largest_cluster[0]))

    def frame(self) -> Frame:
        """What the renderer draws of the current state: the routes and intruders, every aircraft with its trail and goal."""
        scenario = self.scenario
        if scenario is None:
            raise RuntimeError("call reset() before render()")
        fleet = [
            FlightMark(
                state["x"], state["y"], state["heading"], state["goal"], np.asarray(trail).reshape(-1, 2), state["alive"]
            )
            for state, trail in zip(self.aircraft_states, self.trails, strict=True)
        ]
        routes = RouteMarks(scenario.routes, scenario.intruder_velocity, self.intruder_positions)
        caption = f"step {self.env_steps}, {len(self.agents)} of {len(self.possible_agents)} aircraft flying"
        return Frame(routes, fleet, caption=caption, multi_agent=True)
