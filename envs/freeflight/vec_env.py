"""FreeFlightVecEnv: many FreeFlight envs stepped at once with array operations, as an SB3 VecEnv."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from freeflight import scenario as sc
from freeflight.env import FreeFlightEnv, exit_steps

_FAR = 1e9  # where unused route slots sit: never near, never nearest
_NEVER = np.iinfo(np.int64).max // 2
_SPEED_CHANGES = np.repeat(np.array(sc.SPEED_CHANGES, dtype=np.float64) * sc.SPEED_STEP, 3)
_HEADING_CHANGES = np.tile(np.array(sc.HEADING_CHANGES, dtype=np.float64) * sc.HEADING_STEP, 3)
_TWO_PI = 2 * math.pi


class FreeFlightVecEnv(VecEnv):
    """``n_envs`` FreeFlight envs with the dynamics, rewards, info protocol and auto-reset of
    :class:`~freeflight.FreeFlightEnv`, stepped together with NumPy array operations.

    Every sub-env keeps its own random generator, seeded as Gymnasium seeds an env, so sub-env
    ``i`` seeded with ``s`` plays exactly the episodes that ``FreeFlightEnv().reset(seed=s)`` and
    its later resets play. Finished sub-envs reset themselves; their ``info`` holds
    ``terminal_observation`` and ``TimeLimit.truncated`` as SB3's VecEnvs do.

    Wrap it in ``VecMonitor`` for SB3's episode statistics. ``queue_scenarios`` lines up
    ``(seed, options)`` pairs that the next resets take in order, which lets a paired evaluation
    keep every sub-env busy.

    :param n_envs: number of envs.
    :param env_kwargs: :class:`~freeflight.FreeFlightEnv`'s arguments (``render_mode`` aside).
    """

    def __init__(self, n_envs: int, **env_kwargs: Any) -> None:
        if not isinstance(n_envs, int) or isinstance(n_envs, bool) or n_envs < 1:
            raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
        if env_kwargs.get("render_mode") is not None:
            raise ValueError("FreeFlightVecEnv does not render; render a FreeFlightEnv with the same seed instead")
        self.spec_env = FreeFlightEnv(**env_kwargs)  # validates the arguments and builds the spaces
        super().__init__(n_envs, self.spec_env.observation_space, self.spec_env.action_space)
        env = self.spec_env
        self.env_kwargs = dict(env_kwargs)
        self.action_repeat, self.max_steps, self.k = env.action_repeat, env.max_steps, env.n_observed
        self.global_observation = env.observation_mode == "global"
        n, routes = n_envs, env.n_routes_range[1]
        self._rows = np.arange(n)
        self._row_offsets = (self._rows * routes)[:, None]
        self._x, self._y = np.zeros(n), np.zeros(n)
        self._speed, self._heading = np.zeros(n), np.zeros(n)
        self._goal_x, self._goal_y = np.zeros(n), np.zeros(n)
        self._t = np.zeros(n, dtype=np.int64)
        self._n_routes = np.zeros(n, dtype=np.int64)
        self._position = np.full((n, routes), _FAR, dtype=np.complex128)
        self._start = np.full((n, routes), _FAR, dtype=np.complex128)
        self._velocity = np.zeros((n, routes), dtype=np.complex128)
        self._path = np.zeros((n, routes))
        self._exit_step = np.full((n, routes), _NEVER, dtype=np.int64)
        self._velocity_features = np.zeros((n, routes, 2))
        self._noise = np.zeros((n, self.max_steps, 2))
        self._distances = np.full((n, routes), _FAR)
        self._rngs: list[np.random.Generator | None] = [None] * n
        self.episode_seeds: list[int | None] = [None] * n
        self.episode_tags: list[Any] = [None] * n
        self._queue: deque[tuple[int | None, dict[str, Any] | None, Any]] = deque()
        self._actions = np.zeros(n, dtype=np.int64)

    # ------------------------------------------------------------------ episodes
    def queue_scenarios(
        self, scenarios: Iterable[tuple[int | None, dict[str, Any] | None]], tags: Iterable[Any] | None = None
    ) -> None:
        """Line up ``(seed, options)`` pairs for the coming resets, first come first served.

        :param scenarios: the pairs.
        :param tags: optional label of each scenario; ``episode_tags[i]`` tells which one sub-env ``i``
            is playing (None for an episode that did not come from the queue).
        """
        scenarios = list(scenarios)
        tags = [None] * len(scenarios) if tags is None else list(tags)
        if len(tags) != len(scenarios):
            raise ValueError(f"got {len(tags)} tags for {len(scenarios)} scenarios")
        for (seed, options), tag in zip(scenarios, tags, strict=True):
            self._queue.append((None if seed is None else int(seed), options, tag))

    def clear_queue(self) -> None:
        self._queue.clear()

    @property
    def queued(self) -> int:
        """Scenarios still waiting in the queue."""
        return len(self._queue)

    def _reset_row(self, i: int, seed: int | None, options: dict[str, Any] | None, tag: Any = None) -> None:
        if seed is not None or self._rngs[i] is None:
            self._rngs[i] = seeding.np_random(seed)[0]
        env = self.spec_env
        scenario = sc.draw_episode(
            self._rngs[i], env.n_routes_range, options, env.catalogue, env.random_routes, self.max_steps, env.noise,
            fixed_count=self.k if self.global_observation else None,
        )  # fmt: skip
        self.episode_seeds[i] = seed
        self.episode_tags[i] = tag
        n = scenario.n_routes
        self._x[i], self._y[i] = scenario.ownship_position
        self._speed[i], self._heading[i] = scenario.ownship_speed, scenario.ownship_heading
        self._goal_x[i], self._goal_y[i] = scenario.goal
        self._t[i] = 0
        self._n_routes[i] = n
        position = scenario.intruder_position[:, 0] + 1j * scenario.intruder_position[:, 1]
        self._position[i, :n], self._position[i, n:] = position, _FAR
        self._start[i, :n], self._start[i, n:] = scenario.routes[:, 0, 0] + 1j * scenario.routes[:, 0, 1], _FAR
        self._velocity[i, :n] = scenario.intruder_velocity[:, 0] + 1j * scenario.intruder_velocity[:, 1]
        self._velocity[i, n:] = 0
        self._path[i, :n] = sc.exit_distance(scenario.routes[:, 0], scenario.intruder_velocity)
        self._exit_step[i, :n] = exit_steps(sc.exit_distance(scenario.intruder_position, scenario.intruder_velocity), 0)
        self._exit_step[i, n:] = _NEVER
        self._velocity_features[i, :n] = (scenario.intruder_velocity + sc.MAX_SPEED) / (2 * sc.MAX_SPEED)
        self._noise[i] = scenario.noise
        self._distances[i] = np.abs(self._position[i] - complex(self._x[i], self._y[i]))

    def _next_reset(self, i: int) -> None:
        seed, options, tag = self._queue.popleft() if self._queue else (None, None, None)
        self._reset_row(i, seed, options, tag)

    def reset(self) -> VecEnvObs:
        for i in range(self.num_envs):
            if self._seeds[i] is not None or self._options[i] or not self._queue:
                self._reset_row(i, self._seeds[i], self._options[i] or None)
            else:
                self._next_reset(i)
        self._reset_seeds()
        self._reset_options()
        return self._observe()

    # ------------------------------------------------------------------ dynamics
    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        if actions.shape not in ((self.num_envs,), (self.num_envs, 1)) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(
                f"actions must be {self.num_envs} ints in Discrete({sc.N_ACTIONS}), "
                f"got shape {actions.shape} and dtype {actions.dtype}"
            )
        actions = actions.reshape(self.num_envs)
        bad = (actions < 0) | (actions >= sc.N_ACTIONS)
        if bad.any():
            raise ValueError(
                f"actions must lie in Discrete({sc.N_ACTIONS}) (0..{sc.N_ACTIONS - 1}); got {actions[bad].tolist()}"
            )
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        env = self.spec_env
        n = self.num_envs
        speed_change, heading_change = _SPEED_CHANGES[self._actions], _HEADING_CHANGES[self._actions]
        goal_part, safety_part = np.zeros(n), np.zeros(n)
        conflict_steps, steps = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        collided, reached = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        active = np.ones(n, dtype=bool)
        nearest = self._distances.min(axis=1)
        distance_before = np.hypot(self._x - self._goal_x, self._y - self._goal_y) if env.progress_reward else None
        for _ in range(self.action_repeat):
            noise = self._noise[self._rows, np.minimum(self._t, self.max_steps - 1)]
            speed = np.clip(self._speed + speed_change + noise[:, 0], sc.MIN_SPEED, sc.MAX_SPEED)
            heading = np.mod(self._heading + heading_change + noise[:, 1], _TWO_PI)
            x = np.clip(self._x + speed * np.cos(heading), 0.0, sc.AIRSPACE_SIZE)
            y = np.clip(self._y + speed * np.sin(heading), 0.0, sc.AIRSPACE_SIZE)
            if active.all():
                self._speed, self._heading, self._x, self._y = speed, heading, x, y
                self._t += 1
                self._position += self._velocity
            else:
                self._speed = np.where(active, speed, self._speed)
                self._heading = np.where(active, heading, self._heading)
                self._x, self._y = np.where(active, x, self._x), np.where(active, y, self._y)
                self._t += active
                self._position += self._velocity * active[:, None]
            due = self._exit_step <= self._t[:, None]
            if due.any():
                rows, cols = np.nonzero(due)
                self._position[rows, cols] = self._start[rows, cols]
                self._exit_step[rows, cols] = exit_steps(self._path[rows, cols], self._t[rows])
            self._distances = np.abs(self._position - (self._x + 1j * self._y)[:, None])
            step_nearest = self._distances.min(axis=1)
            nearest = np.where(active, step_nearest, nearest)
            collision_now = active & (step_nearest < sc.NMAC_DISTANCE)
            conflict_now = active & ~collision_now & (step_nearest < sc.CONFLICT_DISTANCE)
            reach_now = active & ~collision_now & (np.hypot(self._x - self._goal_x, self._y - self._goal_y) < sc.GOAL_RADIUS)
            plain_now = active & ~(collision_now | conflict_now | reach_now)
            safety_part += env.collision_penalty * collision_now + env.conflict_penalty * conflict_now
            goal_part += env.goal_reward * reach_now + env.step_penalty * plain_now
            conflict_steps += collision_now | conflict_now
            steps += active
            collided |= collision_now
            reached |= reach_now
            active &= ~(collision_now | reach_now | (self._t >= self.max_steps))
            if not active.any():
                break
        if distance_before is not None:
            distance_after = np.hypot(self._x - self._goal_x, self._y - self._goal_y)
            goal_part += env.progress_reward * (distance_before - distance_after) / sc.AIRSPACE_SIZE
        terminated = collided | reached
        truncated = ~terminated & (self._t >= self.max_steps)
        dones = terminated | truncated
        obs = self._observe()
        infos = self._infos(goal_part, safety_part, collided, reached, conflict_steps, steps, nearest)
        finished = np.flatnonzero(dones)
        if len(finished):
            for i in finished:
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(truncated[i])
                self._next_reset(i)
            obs[finished] = self._observe(finished)
        rewards = (goal_part + safety_part).astype(np.float32)
        return obs, rewards, dones, infos

    def _infos(
        self,
        goal_part: np.ndarray,
        safety_part: np.ndarray,
        collided: np.ndarray,
        reached: np.ndarray,
        conflict_steps: np.ndarray,
        steps: np.ndarray,
        nearest: np.ndarray,
    ) -> list[dict[str, Any]]:
        goal_distance = np.hypot(self._x - self._goal_x, self._y - self._goal_y)
        columns = zip(
            safety_part.tolist(), goal_part.tolist(), collided.tolist(), reached.tolist(), conflict_steps.tolist(),
            steps.tolist(), self._t.tolist(), goal_distance.tolist(), nearest.tolist(), self._n_routes.tolist(), strict=False,
        )  # fmt: skip
        return [
            {
                "safety_reward": s,
                "goal_reward": g,
                "is_collision": c,
                "is_conflict": k > 0,
                "is_success": r,
                "conflict_steps": k,
                "env_steps": e,
                "episode_env_steps": t,
                "goal_distance": d,
                "intruder_distance": m,
                "n_routes": nr,
            }  # fmt: skip
            for s, g, c, r, k, e, t, d, m, nr in columns
        ]

    # ------------------------------------------------------------------ observations
    def _observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Observations of all sub-envs, or of ``rows`` only, laid out as FreeFlightEnv's."""
        index = self._rows if rows is None else rows
        m = self.k
        obs = np.empty((len(index), 4 * m + 8), dtype=np.float32)
        position = self._position if rows is None else self._position[index]
        x, y = self._x[index], self._y[index]
        if self.global_observation:
            nearest_position = position[:, :m]
            velocity_features = self._velocity_features[index, :m]
        else:
            order = np.argsort(self._distances[index], axis=1, kind="stable")
            counts = self._n_routes[index]
            top = order[:, :m]
            if m > order.shape[1] or (counts < m).any():  # fewer routes than k: repeat the farthest
                top = np.pad(top, ((0, 0), (0, max(0, m - top.shape[1]))))
                farthest = order[np.arange(len(index)), counts - 1]
                top = np.where(np.arange(m)[None, :] >= counts[:, None], farthest[:, None], top)
            # Flat indices into the (rows, routes) arrays: cheaper than take_along_axis.
            flat = top + (index * position.shape[1])[:, None] if rows is not None else top + self._row_offsets
            nearest_position = self._position.ravel()[flat]
            velocity_features = self._velocity_features.reshape(-1, 2)[flat]
        if self.spec_env.relative_positions:
            nearest_position = nearest_position - (x + 1j * y)[:, None]
        block = obs[:, : 4 * m].reshape(len(index), m, 4)
        block[..., 0] = nearest_position.real * (1.0 / sc.AIRSPACE_SIZE)
        block[..., 1] = nearest_position.imag * (1.0 / sc.AIRSPACE_SIZE)
        block[..., 2:] = velocity_features
        speed, heading = self._speed[index], self._heading[index]
        goal_x, goal_y = self._goal_x[index], self._goal_y[index]
        if self.spec_env.relative_positions:
            goal_x, goal_y = goal_x - x, goal_y - y
        own = obs[:, 4 * m :]
        own[:, 0] = x * (1.0 / sc.AIRSPACE_SIZE)
        own[:, 1] = y * (1.0 / sc.AIRSPACE_SIZE)
        own[:, 2] = (speed * np.cos(heading) + sc.MAX_SPEED) * (1.0 / (2 * sc.MAX_SPEED))
        own[:, 3] = (speed * np.sin(heading) + sc.MAX_SPEED) * (1.0 / (2 * sc.MAX_SPEED))
        own[:, 4] = (speed - sc.MIN_SPEED) * (1.0 / (sc.MAX_SPEED - sc.MIN_SPEED))
        own[:, 5] = heading * (1.0 / _TWO_PI)
        own[:, 6] = goal_x * (1.0 / sc.AIRSPACE_SIZE)
        own[:, 7] = goal_y * (1.0 / sc.AIRSPACE_SIZE)
        return obs

    # ------------------------------------------------------------------ the rest of the VecEnv API
    def close(self) -> None:
        return None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attributes shared by every sub-env (they all have ``spec_env``'s settings)."""
        return [getattr(self.spec_env, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError("FreeFlightVecEnv's settings are fixed at construction; build a new one to change them")

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        raise AttributeError(f"FreeFlightVecEnv has no per-env Env objects to call {method_name!r} on")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]
