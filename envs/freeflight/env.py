"""The FreeFlight environment: one free-flight aircraft among en-route traffic (Wang et al., T-ITS)."""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from freeflight import scenario as sc
from freeflight.scenario import NRoutes

OBSERVATION_MODES = ("knn", "global")
_POSITION_SCALE = 1.0 / sc.AIRSPACE_SIZE
_VELOCITY_SCALE = 1.0 / (2 * sc.MAX_SPEED)
_SPEED_SCALE = 1.0 / (sc.MAX_SPEED - sc.MIN_SPEED)
_HEADING_SCALE = 1.0 / (2 * math.pi)


class FreeFlightEnv(gym.Env):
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

    ## Action Space

    ``Discrete(9)``: ``action = 3 * speed + heading`` with speed in {0: decelerate, 1: keep,
    2: accelerate} (steps of 5/30 px/step, kept within [50/30, 80/30]) and heading in {0: left,
    1: keep, 2: right} (5 degrees; left is counter-clockwise). Reshaping nine per-action values to
    (3, 3) gives rows = speed and columns = heading. The decision is repeated for ``action_repeat``
    env steps. Each env step adds zero-mean Gaussian noise to the speed (sigma 2/30 px/step) and
    heading (sigma 4 degrees), scaled by ``noise``.

    ## Observation Space

    ``Box(low, high, (4 * m + 8,), float32)`` with per-feature bounds (see
    :func:`freeflight.scenario.observation_bounds`):

    * ``m`` intruders, 4 values each: x / 800, y / 800, (vx + v_max) / (2 v_max), (vy + v_max) / (2 v_max).
      ``"knn"`` (SafeDQN-X, default): the ``k_neighbors`` nearest, sorted by distance; with fewer
      routes than ``k`` the farthest intruder is repeated. ``"global"``: every intruder in route
      order, which needs a fixed ``n_routes``. With ``relative_positions=True`` the intruders' and
      the goal's x, y are relative to the ownship (in [-1, 1]).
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
    :param render_mode: ``"rgb_array"`` or ``"human"``.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        n_routes: NRoutes = (3, 25),
        observation: str = "knn",
        k_neighbors: int = 3,
        action_repeat: int = 5,
        max_steps: int = sc.MAX_STEPS,
        noise: float = 1.0,
        goal_reward: float = 1.0,
        collision_penalty: float = -1.0,
        conflict_penalty: float = -0.5,
        step_penalty: float = -0.0001,
        progress_reward: float = 0.0,
        relative_positions: bool = False,
        route_seed: int = 0,
        random_routes: bool = False,
        render_mode: str | None = None,
    ) -> None:
        self.n_routes_range = sc.validate_n_routes(n_routes)
        if observation not in OBSERVATION_MODES:
            raise ValueError(f"observation must be one of {OBSERVATION_MODES}, got {observation!r}")
        if observation == "global" and self.n_routes_range[0] != self.n_routes_range[1]:
            raise ValueError(
                f"observation='global' lists every intruder, so it needs a fixed int n_routes; got the range {n_routes!r}"
            )
        if not isinstance(k_neighbors, (int, np.integer)) or isinstance(k_neighbors, bool) or k_neighbors < 1:
            raise ValueError(f"k_neighbors must be an int >= 1, got {k_neighbors!r}")
        for name, value in (("action_repeat", action_repeat), ("max_steps", max_steps)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if not (isinstance(noise, (int, float)) and math.isfinite(noise) and noise >= 0):
            raise ValueError(f"noise must be a finite scale >= 0 (0 disables noise, 1 is the paper's), got {noise!r}")
        rewards = {
            "goal_reward": goal_reward,
            "collision_penalty": collision_penalty,
            "conflict_penalty": conflict_penalty,
            "step_penalty": step_penalty,
        }
        for name, value in rewards.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        for name in ("collision_penalty", "conflict_penalty"):
            if rewards[name] > 0:
                raise ValueError(
                    f"{name} is a safety reward and must be <= 0 (the reward-split protocol), got {rewards[name]}"
                )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")

        self.observation_mode = observation
        self.k_neighbors = int(k_neighbors)
        self.action_repeat = int(action_repeat)
        self.max_steps = int(max_steps)
        self.noise = float(noise)
        self.goal_reward = float(goal_reward)
        self.collision_penalty = float(collision_penalty)
        self.conflict_penalty = float(conflict_penalty)
        self.step_penalty = float(step_penalty)
        self.progress_reward = float(progress_reward)
        self.relative_positions = bool(relative_positions)
        self.route_seed = int(route_seed)
        self.random_routes = bool(random_routes)
        self.render_mode = render_mode
        self.catalogue = sc.route_catalogue(self.route_seed)

        self.n_observed = self.n_routes_range[0] if observation == "global" else self.k_neighbors
        low, high = sc.observation_bounds(self.n_observed, self.relative_positions)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Discrete(sc.N_ACTIONS)

        self.scenario: sc.Scenario | None = None
        self.trail: list[tuple[float, float]] = []
        self._renderer: Any = None

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        scenario = sc.draw_episode(
            self.np_random, self.n_routes_range, options, self.catalogue, self.random_routes, self.max_steps, self.noise,
            fixed_count=self.n_observed if self.observation_mode == "global" else None,
        )  # fmt: skip
        self._load(scenario)
        return self._observation(), self._info(0.0, 0.0, False, False, False, 0, 0)

    def _load(self, scenario: sc.Scenario) -> None:
        self.scenario = scenario
        n = scenario.n_routes
        self._t = 0
        self._x, self._y = float(scenario.ownship_position[0]), float(scenario.ownship_position[1])
        self._speed = float(scenario.ownship_speed)
        self._heading = float(scenario.ownship_heading)
        self._goal_x, self._goal_y = float(scenario.goal[0]), float(scenario.goal[1])
        # Intruders as complex numbers: one array op moves, differences or measures all of them.
        self._start = scenario.routes[:, 0, 0] + 1j * scenario.routes[:, 0, 1]
        self._velocity = scenario.intruder_velocity[:, 0] + 1j * scenario.intruder_velocity[:, 1]
        self._position = scenario.intruder_position[:, 0] + 1j * scenario.intruder_position[:, 1]
        self._path = sc.exit_distance(scenario.routes[:, 0], scenario.intruder_velocity)
        self._exit_step = exit_steps(sc.exit_distance(scenario.intruder_position, scenario.intruder_velocity), 0)
        self._next_exit = int(self._exit_step.min())
        self._velocity_features = np.stack(
            [(scenario.intruder_velocity[:, 0] + sc.MAX_SPEED), (scenario.intruder_velocity[:, 1] + sc.MAX_SPEED)], axis=1
        ) / (2 * sc.MAX_SPEED)
        self._noise = scenario.noise.tolist()
        self._distances = np.abs(self._position - complex(self._x, self._y))
        self._n = n
        self._episode_over = False
        self.trail = [(self._x, self._y)]

    # ------------------------------------------------------------------ step
    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        if self.scenario is None:
            raise RuntimeError("call reset() before step()")
        if self._episode_over:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset() before step()")
        action = check_action(action)
        speed_change = sc.SPEED_CHANGES[action // 3] * sc.SPEED_STEP
        heading_change = sc.HEADING_CHANGES[action % 3] * sc.HEADING_STEP
        goal_part = safety_part = 0.0
        collided = reached = False
        distance_before = math.hypot(self._x - self._goal_x, self._y - self._goal_y)
        conflict_steps = steps = 0
        two_pi = 2 * math.pi
        for _ in range(self.action_repeat):
            t = self._t
            speed_noise, heading_noise = self._noise[t]
            self._speed = min(max(self._speed + speed_change + speed_noise, sc.MIN_SPEED), sc.MAX_SPEED)
            self._heading = (self._heading + heading_change + heading_noise) % two_pi
            self._x = min(max(self._x + self._speed * math.cos(self._heading), 0.0), sc.AIRSPACE_SIZE)
            self._y = min(max(self._y + self._speed * math.sin(self._heading), 0.0), sc.AIRSPACE_SIZE)
            self._t = t = t + 1
            self._position += self._velocity
            if t >= self._next_exit:
                self._reenter(t)
            self._distances = distances = np.abs(self._position - complex(self._x, self._y))
            nearest = float(_minimum(distances))
            steps += 1
            self.trail.append((self._x, self._y))
            if nearest < sc.NMAC_DISTANCE:
                safety_part += self.collision_penalty
                conflict_steps += 1
                collided = True
                break
            in_conflict = nearest < sc.CONFLICT_DISTANCE
            if in_conflict:
                safety_part += self.conflict_penalty
                conflict_steps += 1
            if math.hypot(self._x - self._goal_x, self._y - self._goal_y) < sc.GOAL_RADIUS:
                goal_part += self.goal_reward
                reached = True
                break
            if not in_conflict:
                goal_part += self.step_penalty
            if t >= self.max_steps:
                break
        if self.progress_reward:
            distance_after = math.hypot(self._x - self._goal_x, self._y - self._goal_y)
            goal_part += self.progress_reward * (distance_before - distance_after) / sc.AIRSPACE_SIZE
        terminated = collided or reached
        truncated = not terminated and self._t >= self.max_steps
        self._episode_over = terminated or truncated
        info = self._info(goal_part, safety_part, collided, conflict_steps > 0, reached, conflict_steps, steps)
        if self.render_mode == "human":
            self.render()
        return self._observation(), goal_part + safety_part, terminated, truncated, info

    def _reenter(self, t: int) -> None:
        """Send intruders that have left the airspace back to their route's start."""
        due = self._exit_step <= t
        self._position[due] = self._start[due]
        self._exit_step[due] = exit_steps(self._path[due], t)
        self._next_exit = int(self._exit_step.min())

    # ------------------------------------------------------------------ observation and info
    def _observation(self) -> np.ndarray:
        obs = np.empty(self.observation_space.shape, dtype=np.float32)
        m = self.n_observed
        if self.observation_mode == "knn":
            order = self._distances.argsort(kind="stable")[:m]
            if len(order) < m:  # fewer routes than k: repeat the farthest intruder
                order = np.concatenate([order, np.full(m - len(order), order[-1])])
        else:
            order = slice(None)
        block = obs[: 4 * m].reshape(m, 4)
        position = self._position[order]
        if self.relative_positions:
            position = position - complex(self._x, self._y)
        # A complex array viewed as float64 pairs is (x, y) per intruder, with no copy.
        block[:, :2] = position.view(np.float64).reshape(m, 2) * (1.0 / sc.AIRSPACE_SIZE)
        block[:, 2:] = self._velocity_features[order]
        x, y, speed, heading = self._x, self._y, self._speed, self._heading
        goal_x, goal_y = (self._goal_x - x, self._goal_y - y) if self.relative_positions else (self._goal_x, self._goal_y)
        obs[4 * m :] = (
            x * _POSITION_SCALE,
            y * _POSITION_SCALE,
            (speed * math.cos(heading) + sc.MAX_SPEED) * _VELOCITY_SCALE,
            (speed * math.sin(heading) + sc.MAX_SPEED) * _VELOCITY_SCALE,
            (speed - sc.MIN_SPEED) * _SPEED_SCALE,
            heading * _HEADING_SCALE,
            goal_x * _POSITION_SCALE,
            goal_y * _POSITION_SCALE,
        )
        return obs

    def _info(
        self,
        goal_part: float,
        safety_part: float,
        collided: bool,
        conflict: bool,
        reached: bool,
        conflict_steps: int,
        steps: int,
    ) -> dict[str, Any]:
        return {
            "safety_reward": safety_part,
            "goal_reward": goal_part,
            "is_collision": collided,
            "is_conflict": conflict,
            "is_success": reached,
            "conflict_steps": conflict_steps,
            "env_steps": steps,
            "episode_env_steps": self._t,
            "goal_distance": math.hypot(self._x - self._goal_x, self._y - self._goal_y),
            "intruder_distance": float(self._distances.min()),
            "n_routes": self._n,
        }

    # ------------------------------------------------------------------ state for rendering and explanation
    @property
    def ownship_state(self) -> dict[str, float]:
        """The ownship's x, y (px), speed (px/step) and heading (radians)."""
        return {"x": self._x, "y": self._y, "speed": self._speed, "heading": self._heading}

    @property
    def intruder_positions(self) -> np.ndarray:
        """(n, 2) intruder positions in px."""
        return np.stack([self._position.real, self._position.imag], axis=1)

    @property
    def ownship_steps(self) -> int:
        """Env steps taken in this episode."""
        return self._t

    @property
    def goal(self) -> np.ndarray:
        return np.array([self._goal_x, self._goal_y])

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human' to the env")
            return None
        if self.scenario is None:
            raise RuntimeError("call reset() before render()")
        from freeflight.rendering import AirspaceRenderer

        if self._renderer is None:
            self._renderer = AirspaceRenderer(human=self.render_mode == "human")
        return self._renderer.draw(self)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


_minimum = np.minimum.reduce


def exit_steps(remaining: np.ndarray, now: int) -> np.ndarray:
    """The env step at which an intruder with ``remaining`` px to fly inside the airspace at step ``now`` leaves it.

    Exits are scheduled rather than detected, so the per-step work is one comparison with the
    earliest exit. The 1e-9 px margin keeps a scheduled-in position strictly inside the airspace.
    """
    return now + np.floor((remaining - 1e-9) / sc.INTRUDER_SPEED).astype(np.int64) + 1


def check_action(action: Any) -> int:
    """Return the action as an int in 0..8, or raise a ValueError that says what was given."""
    if isinstance(action, (int, np.integer)) and not isinstance(action, bool):
        value = int(action)
    elif isinstance(action, np.ndarray) and action.size == 1 and np.issubdtype(action.dtype, np.integer):
        value = int(action.reshape(()))
    else:
        raise ValueError(f"action must be an int in Discrete({sc.N_ACTIONS}) (0..{sc.N_ACTIONS - 1}), got {action!r}")
    if not 0 <= value < sc.N_ACTIONS:
        raise ValueError(f"action must lie in Discrete({sc.N_ACTIONS}) (0..{sc.N_ACTIONS - 1}), got {value}")
    return value
