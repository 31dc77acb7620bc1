"""What FreeFlight's two SB3 VecEnvs share: rows that are arrays of one vectorised core, not ``Env`` objects.

:class:`FreeFlightRows` holds the construction (settings, spaces, the refusal to render), the seeds and
options of the next reset and the per-unit random generators (a unit is what one seed starts: a
sub-env of :class:`~freeflight.FreeFlightVecEnv`, an airspace of
:class:`~freeflight.FreeFlightMultiAgentVecEnv`), the scenario queue, the action check, SB3's
terminal-observation keys, ``get_attr`` and the refusals of the methods that need ``Env`` objects.
A subclass says what a unit starts and how a decision ends.
"""

from __future__ import annotations

from abc import abstractmethod
from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any, ClassVar, Generic, TypeVar

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs

from freeflight import scenario as sc
from freeflight.checks import QueueEntry, checked_actions, checked_queue, checked_rows, checked_seed
from freeflight.settings import FreeFlightSettings

#: The settings class of a VecEnv's rows.
SettingsType = TypeVar("SettingsType", bound=FreeFlightSettings)


class FreeFlightRows(VecEnv, Generic[SettingsType]):
    """An SB3 VecEnv whose rows are the rows of one FreeFlight core.

    :param n_units: the units (sub-envs or airspaces), each started by one seed.
    :param rows_per_unit: rows of each unit (1, or the aircraft of an airspace).
    :param settings: the env settings, shared by every row.
    :param env_kwargs: the keyword arguments the settings came from (kept as ``env_kwargs``).
    """

    #: What a row is, in the refusals' messages ("per-env", "per-row"), and what the rows are ("envs", "rows").
    row_name: ClassVar[str] = "per-env"
    rows_name: ClassVar[str] = "envs"
    #: What one queued pair is called in the queue's messages.
    queue_noun: ClassVar[str] = "scenario"
    #: What each row is, in the action check's message.
    action_rows: ClassVar[str] = ""
    #: The per-row state that ``get_attr`` reads (after the first reset).
    per_row_attributes: ClassVar[tuple[str, ...]] = ()
    #: The attributes every row shares: the settings (with their derived values), the spaces, ...
    shared_attributes: ClassVar[tuple[str, ...]] = ()
    #: The shared attributes that are the VecEnv's own, not its settings'.
    own_attributes: ClassVar[tuple[str, ...]] = ("settings", "observation_space", "action_space")
    #: What to say instead of rendering.
    render_hint: ClassVar[str] = ""

    def __init__(self, n_units: int, rows_per_unit: int, settings: SettingsType, env_kwargs: dict[str, Any]) -> None:
        self.settings: SettingsType = settings
        self.env_kwargs = dict(env_kwargs)
        self.n_units, self.rows_per_unit = n_units, rows_per_unit
        n_rows = n_units * rows_per_unit
        low, high = settings.observation_bounds()
        super().__init__(n_rows, spaces.Box(low, high, dtype=np.float32), spaces.Discrete(sc.N_ACTIONS))
        self._rngs: list[np.random.Generator | None] = [None] * n_units
        #: The seed of each row's episode (None: not from a seed).
        self.episode_seeds: list[int | None] = [None] * n_rows
        #: The queue's tag of each row's episode (None: not from the queue).
        self.episode_tags: list[Any] = [None] * n_rows
        self._queue: deque[QueueEntry] = deque()
        self._actions = np.zeros(n_rows, dtype=np.int64)
        self._started = False

    @classmethod
    def _checked_kwargs(cls, env_kwargs: dict[str, Any]) -> dict[str, Any]:
        """``env_kwargs`` without ``render_mode``, which must be None: the rows are arrays, with nothing to render."""
        if env_kwargs.get("render_mode") is not None:
            raise ValueError(f"{cls.__name__} does not render; {cls.render_hint}")
        return {key: value for key, value in env_kwargs.items() if key != "render_mode"}

    # ------------------------------------------------------------------ seeds, options and the queue
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Unit ``j`` gets the seed ``seed + j`` at the next reset; returns each row's unit seed.

        :param seed: an int >= 0, or None for a random one.
        """
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        seed = checked_seed("seed", seed)
        assert seed is not None
        self._seeds = [seed + row // self.rows_per_unit for row in range(self.num_envs)]
        return self._seeds

    def set_options(self, options: list[dict] | dict | None = None) -> None:
        """Options for the next reset: one dict for every row, or a list with one dict (or None) per row.
        A unit reads its first row's."""
        if isinstance(options, (list, tuple)):
            if len(options) != self.num_envs:
                raise ValueError(f"set_options takes one dict or a list of {self.num_envs} (one per row), got {len(options)}")
            bad = [value for value in options if value is not None and not isinstance(value, dict)]
            if bad:
                raise TypeError(f"set_options takes dicts (or None) in its list, got {bad[0]!r}")
            options = [value or {} for value in options]
        elif options is not None and not isinstance(options, dict):
            raise TypeError(f"set_options takes a dict, a list of dicts (one per row) or None, got {options!r}")
        super().set_options(options)

    def queue_scenarios(
        self, scenarios: Iterable[tuple[int | None, dict[str, Any] | None]], tags: Iterable[Any] | None = None
    ) -> None:
        """Line up ``(seed, options)`` pairs for the coming resets, first come first served.

        :param scenarios: the pairs.
        :param tags: optional label of each pair; ``episode_tags[i]`` tells which one row ``i`` is
            playing (None for an episode that did not come from the queue).
        """
        self._queue.extend(checked_queue(scenarios, tags, self.queue_noun))  # all or nothing: a bad pair queues none

    def clear_queue(self) -> None:
        """Drop the pairs still waiting in the queue."""
        self._queue.clear()

    @property
    def queued(self) -> int:
        """Pairs still waiting in the queue."""
        return len(self._queue)

    def _generator(self, unit: int, seed: int | None) -> np.random.Generator:
        """Unit ``unit``'s generator: reseeded, as Gymnasium seeds an env, when ``seed`` is given (or on first use)."""
        rng = self._rngs[unit]
        if seed is not None or rng is None:
            rng = self._rngs[unit] = seeding.np_random(seed)[0]
        return rng

    # ------------------------------------------------------------------ episodes
    def reset(self) -> VecEnvObs:
        for unit in range(self.n_units):
            row = unit * self.rows_per_unit
            seed, options = self._seeds[row], self._options[row]
            if seed is not None or options or not self._queue:
                self._start_unit(unit, seed, options or None)
            else:
                self._start_next(unit)
        self._reset_seeds()
        self._reset_options()
        self._started = True
        return self._first_observations()

    @abstractmethod
    def _start_unit(self, unit: int, seed: int | None, options: dict[str, Any] | None) -> None:
        """Start ``unit`` with ``seed`` (None: its generator goes on) and ``options``, not from the queue."""

    @abstractmethod
    def _start_next(self, unit: int) -> None:
        """Start ``unit`` on the queue's next entry, or (the queue empty) go on from its generator."""

    @abstractmethod
    def _first_observations(self) -> np.ndarray:
        """Every row's observation after a reset."""

    def step_async(self, actions: np.ndarray) -> None:
        if not self._started:
            raise RuntimeError(f"call reset() before step(): the {self.rows_name} have no scenario yet")
        self._actions = checked_actions(actions, self.num_envs, sc.N_ACTIONS, self.action_rows)

    @staticmethod
    def _end_episodes(infos: list[dict[str, Any]], rows: np.ndarray, terminal: np.ndarray, truncated: np.ndarray) -> None:
        """SB3's keys of the rows whose episode ended: ``terminal_observation`` (``terminal[j]`` for ``rows[j]``)
        and ``TimeLimit.truncated`` (True for the step limit only)."""
        for j, row in enumerate(rows.tolist()):
            infos[row]["terminal_observation"] = terminal[j]
            infos[row]["TimeLimit.truncated"] = bool(truncated[row])

    # ------------------------------------------------------------------ the rest of the VecEnv API
    def close(self) -> None:
        return None

    def _rows(self, indices: VecEnvIndices) -> list[int]:
        """The rows that ``indices`` names, checked (negative ones count from the end, as in a list)."""
        return checked_rows(self._get_indices(indices), self.num_envs, self.rows_name)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """An attribute of each row: a setting or space they all share (:attr:`shared_attributes`), or the
        per-row state (:attr:`per_row_attributes`)."""
        rows = self._rows(indices)
        if attr_name in self.per_row_attributes:
            if not self._started:  # an AttributeError, so that has_attr stays an honest yes/no
                raise AttributeError(f"{attr_name!r} is the state of an episode; call reset() first")
            return self._row_attribute(attr_name, rows)
        if attr_name in self.shared_attributes:
            if attr_name == "render_mode":
                return [None for _ in rows]
            value = getattr(self if attr_name in self.own_attributes else self.settings, attr_name)
            return [value for _ in rows]
        raise AttributeError(
            f"{type(self).__name__}.get_attr has no {attr_name!r}{self._missing_hint(attr_name)}; it reads the shared "
            f"settings and spaces {list(self.shared_attributes)} and the {self.row_name} state {list(self.per_row_attributes)}"
        )

    @abstractmethod
    def _row_attribute(self, attr_name: str, rows: list[int]) -> list[Any]:
        """The per-row attribute ``attr_name`` of each of ``rows``."""

    def _missing_hint(self, attr_name: str) -> str:
        """A hint for an attribute that ``get_attr`` does not have (for instance where to find it)."""
        return ""

    # Rows are arrays of one core, not Env objects: settings fixed at construction, no methods to call, no
    # wrappers, no images.
    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"{type(self).__name__}'s settings are fixed at construction; build a new one to change them")

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        raise AttributeError(f"{type(self).__name__} has no {self.row_name} Env objects to call {method_name!r} on")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        if not isinstance(wrapper_class, type):
            raise TypeError(f"wrapper_class must be a class (a gymnasium.Wrapper), got {wrapper_class!r}")
        return [False for _ in self._rows(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]
