"""FreeFlightVecEnv: many FreeFlight envs stepped at once with array operations, as an SB3 VecEnv."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import fields
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from freeflight import scenario as sc
from freeflight.core import FreeFlightCore, draw_scenario
from freeflight.observation import observation_bounds
from freeflight.settings import FreeFlightSettings, Setting

#: Per-env state that ``get_attr`` reads from each sub-env, as :class:`~freeflight.FreeFlightEnv` exposes it.
PER_ENV_ATTRIBUTES = ("ownship_state", "intruder_positions", "ownship_steps", "goal", "scenario", "np_random")
#: Attributes every sub-env shares: the settings (with their derived values) and the spaces.
SHARED_ATTRIBUTES = (
    *(f.name for f in fields(FreeFlightSettings)),
    "n_routes_range", "observation_mode", "n_observed", "catalogue",
    "settings", "observation_space", "action_space", "render_mode",
)  # fmt: skip


def checked_actions(actions: np.ndarray, n_rows: int, rows: str = "") -> np.ndarray:
    """``actions`` as ``n_rows`` ints in ``Discrete(N_ACTIONS)``, or a ValueError saying what they are.

    :param actions: shape (n_rows,) or (n_rows, 1), an integer dtype.
    :param n_rows: the VecEnv's rows.
    :param rows: what a row is, for the message (" (one per aircraft)").
    """
    actions = np.asarray(actions)
    if actions.shape not in ((n_rows,), (n_rows, 1)) or not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(
            f"actions must be {n_rows} ints in Discrete({sc.N_ACTIONS}){rows}, "
            f"got shape {actions.shape} and dtype {actions.dtype}"
        )
    actions = actions.reshape(n_rows)
    bad = (actions < 0) | (actions >= sc.N_ACTIONS)
    if bad.any():
        raise ValueError(f"actions must lie in Discrete({sc.N_ACTIONS}) (0..{sc.N_ACTIONS - 1}); got {actions[bad].tolist()}")
    return actions


def checked_queue(
    scenarios: Iterable[tuple[int | None, dict[str, Any] | None]], tags: Iterable[Any] | None, noun: str = "scenario"
) -> list[tuple[int | None, dict[str, Any] | None, Any]]:
    """The ``(seed, options, tag)`` entries of a scenario queue, every one checked before any is queued.

    :param scenarios: ``(seed, options)`` pairs: seed an int >= 0 or None, options a dict or None.
    :param tags: one label per pair, or None.
    :param noun: what a pair is called in the error messages ("scenario", "flight").
    :raises TypeError: for something that is not such a pair, or options that are not a dict.
    :raises ValueError: for a bad seed, or as many tags as pairs.
    """
    scenarios = list(scenarios)
    tags = [None] * len(scenarios) if tags is None else list(tags)
    if len(tags) != len(scenarios):
        raise ValueError(f"got {len(tags)} tags for {len(scenarios)} {noun}s")
    checked = []
    for scenario, tag in zip(scenarios, tags, strict=True):
        if isinstance(scenario, str) or not isinstance(scenario, Sequence) or len(scenario) != 2:
            raise TypeError(f"a {noun} must be a (seed, options) pair, got {scenario!r}")
        seed, options = scenario
        valid_seed = isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)) and seed >= 0
        if seed is not None and not valid_seed:
            raise ValueError(f"a {noun}'s seed must be an int >= 0 or None, got {seed!r}")
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"a {noun}'s options must be a dict or None, got {options!r}")
        checked.append((None if seed is None else int(seed), options, tag))
    return checked


class NoEnvObjects:
    """The VecEnv methods that need per-row ``Env`` objects, for VecEnvs that have none (the rows are
    arrays of one vectorised core): settings fixed at construction, no methods to call, no wrappers,
    no images. Put before ``VecEnv`` in the bases; the class needs a ``_rows(indices)``."""

    #: What a row is, in the refusals' messages.
    row_name = "per-env"

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"{type(self).__name__}'s settings are fixed at construction; build a new one to change them")

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        raise AttributeError(f"{type(self).__name__} has no {self.row_name} Env objects to call {method_name!r} on")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._rows(indices)]  # type: ignore[attr-defined]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]  # type: ignore[attr-defined]


class FreeFlightVecEnv(NoEnvObjects, VecEnv):
    """``n_envs`` FreeFlight envs with the dynamics, rewards, info protocol and auto-reset of
    :class:`~freeflight.FreeFlightEnv`, stepped together with NumPy array operations.

    Both run the same :class:`~freeflight.core.FreeFlightCore`. Every sub-env keeps its own random
    generator, seeded as Gymnasium seeds an env, so sub-env ``i`` seeded with ``s`` plays exactly the
    episodes that ``FreeFlightEnv().reset(seed=s)`` and its later resets play. Finished sub-envs reset
    themselves; their ``info`` holds ``terminal_observation`` and ``TimeLimit.truncated`` as SB3's
    VecEnvs do.

    Wrap it in ``VecMonitor`` for SB3's episode statistics. ``queue_scenarios`` lines up
    ``(seed, options)`` pairs that the next resets take in order, which lets a paired evaluation
    keep every sub-env busy.

    :param n_envs: number of envs.
    :param env_kwargs: :class:`~freeflight.FreeFlightEnv`'s arguments (``render_mode`` aside).
    """

    action_repeat = Setting()
    max_steps = Setting()

    def __init__(self, n_envs: int, **env_kwargs: Any) -> None:
        if not isinstance(n_envs, (int, np.integer)) or isinstance(n_envs, (bool, np.bool_)) or n_envs < 1:
            raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
        if env_kwargs.get("render_mode") is not None:
            raise ValueError("FreeFlightVecEnv does not render; render a FreeFlightEnv with the same seed instead")
        env_kwargs.pop("render_mode", None)
        n = int(n_envs)
        self.settings = FreeFlightSettings.from_kwargs(**env_kwargs)
        self.env_kwargs = dict(env_kwargs)
        low, high = observation_bounds(self.settings.n_observed, self.settings.relative_positions)
        self._core = FreeFlightCore(self.settings, n)
        super().__init__(n, spaces.Box(low, high, dtype=np.float32), spaces.Discrete(sc.N_ACTIONS))
        self._rngs: list[np.random.Generator | None] = [None] * n
        self.episode_seeds: list[int | None] = [None] * n
        self.episode_tags: list[Any] = [None] * n
        self._queue: deque[tuple[int | None, dict[str, Any] | None, Any]] = deque()
        self._actions = np.zeros(n, dtype=np.int64)
        self._started = False

    # ------------------------------------------------------------------ episodes
    def queue_scenarios(
        self, scenarios: Iterable[tuple[int | None, dict[str, Any] | None]], tags: Iterable[Any] | None = None
    ) -> None:
        """Line up ``(seed, options)`` pairs for the coming resets, first come first served.

        :param scenarios: the pairs.
        :param tags: optional label of each scenario; ``episode_tags[i]`` tells which one sub-env ``i``
            is playing (None for an episode that did not come from the queue).
        """
        self._queue.extend(checked_queue(scenarios, tags))  # all or nothing: a bad scenario queues none

    def clear_queue(self) -> None:
        """Drop the scenarios still waiting in the queue."""
        self._queue.clear()

    @property
    def queued(self) -> int:
        """Scenarios still waiting in the queue."""
        return len(self._queue)

    def _reset_row(self, i: int, seed: int | None, options: dict[str, Any] | None, tag: Any = None) -> None:
        if seed is not None or self._rngs[i] is None:
            self._rngs[i] = seeding.np_random(seed)[0]
        rng = self._rngs[i]
        assert rng is not None
        self._core.load(i, draw_scenario(self.settings, rng, options))
        self.episode_seeds[i] = seed
        self.episode_tags[i] = tag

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
        self._started = True
        return self._core.observe()

    # ------------------------------------------------------------------ stepping
    def step_async(self, actions: np.ndarray) -> None:
        if not self._started:
            raise RuntimeError("call reset() before step(): the sub-envs have no scenario yet")
        self._actions = checked_actions(actions, self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        core = self._core
        result = core.step(self._actions)
        obs = core.observe()
        infos = core.infos(result)
        dones = result.terminated | result.truncated
        finished = np.flatnonzero(dones)
        if len(finished):
            truncated = result.truncated
            for i in finished.tolist():
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(truncated[i])
                self._next_reset(i)
            obs[finished] = core.observe(finished)
        rewards = (result.goal_part + result.safety_part).astype(np.float32)
        return obs, rewards, dones, infos

    # ------------------------------------------------------------------ the rest of the VecEnv API
    def close(self) -> None:
        return None

    def _rows(self, indices: VecEnvIndices) -> list[int]:
        """The sub-env indices that ``indices`` names, checked (negative ones count from the end, as in a list)."""
        rows = []
        for index in self._get_indices(indices):
            if not isinstance(index, (int, np.integer)) or isinstance(index, (bool, np.bool_)):
                raise TypeError(f"env indices must be ints, got {index!r}")
            if not -self.num_envs <= index < self.num_envs:
                raise IndexError(f"env index {index} is out of range for {self.num_envs} envs (0..{self.num_envs - 1})")
            rows.append(int(index) % self.num_envs)
        return rows

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """An attribute of each sub-env: a setting or space they all share (see :data:`SHARED_ATTRIBUTES`), or
        the per-env state that :class:`~freeflight.FreeFlightEnv` exposes (see :data:`PER_ENV_ATTRIBUTES`)."""
        rows = self._rows(indices)
        if attr_name in PER_ENV_ATTRIBUTES:
            if not self._started:  # an AttributeError, so that has_attr stays an honest yes/no
                raise AttributeError(f"{attr_name!r} is the state of an episode; call reset() first")
            core = self._core
            if attr_name == "scenario":
                return [core.scenarios[i] for i in rows]
            if attr_name == "np_random":
                return [self._rngs[i] for i in rows]
            return [getattr(core, attr_name)(i) for i in rows]
        if attr_name in SHARED_ATTRIBUTES:
            if attr_name == "render_mode":
                return [None for _ in rows]
            source = self if attr_name in ("settings", "observation_space", "action_space") else self.settings
            return [getattr(source, attr_name) for _ in rows]
        hint = " (FreeFlightVecEnv does not record trails: replay the seed in a FreeFlightEnv)" if attr_name == "trail" else ""
        raise AttributeError(
            f"FreeFlightVecEnv.get_attr has no {attr_name!r}{hint}; it reads the shared settings and spaces "
            f"{list(SHARED_ATTRIBUTES)} and the per-env state {list(PER_ENV_ATTRIBUTES)}"
        )

