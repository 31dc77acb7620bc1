"""FreeFlightMultiAgentVecEnv: multi-agent free flight as an SB3 VecEnv, one row per aircraft, so that
one shared model (SafeDQN, DQN, PPO) flies every aircraft."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from freeflight import scenario as sc
from freeflight.multi_agent_core import MultiAgentCore
from freeflight.multi_agent_scenario import MultiAgentSettings, draw_airspace_scenario, draw_flight, flight_seed
from freeflight.observation import observation_bounds
from freeflight.settings import Setting
from freeflight.vec_env import NoEnvObjects, checked_actions, checked_queue

#: Per-row state that ``get_attr`` reads: the aircraft's, or its airspace's.
PER_ROW_ATTRIBUTES = (
    "ownship_state", "goal", "ownship_steps", "intruder_positions", "aircraft_positions", "scenario", "np_random", "alive",
)  # fmt: skip
#: Attributes every row shares: the settings (with their derived values) and the spaces.
SHARED_ATTRIBUTES = (
    *(f.name for f in fields(MultiAgentSettings)),
    "n_routes_range", "observation_mode", "n_observed", "catalogue", "n_scenarios",
    "settings", "observation_space", "action_space", "render_mode",
)  # fmt: skip


@dataclass(frozen=True)
class ScenarioSummary:
    """An airspace scenario that was played out (queued, or with ``respawn=False``).

    :param airspace_seed: its seed (None: drawn from the airspace's generator).
    :param tags: the queue's tag of each aircraft's flight (None for a flight that was not queued).
    :param env_steps: env steps from its start until its last aircraft landed.
    :param largest_cluster: the most controlled aircraft in one connected group of pairwise losses of
        separation at any env step (1 when no two aircraft ever lost separation).
    """

    airspace_seed: int | None
    tags: tuple[Any, ...]
    env_steps: int
    largest_cluster: int


class FreeFlightMultiAgentVecEnv(NoEnvObjects, VecEnv):
    """``n_scenarios`` airspaces of ``n_aircraft`` controlled aircraft each, as an SB3 VecEnv with one
    row per aircraft: row ``s * n_aircraft + i`` is aircraft ``i`` of airspace ``s``. Every aircraft
    has the single env's dynamics, actions (``Discrete(9)``), action repeat, rewards (the
    reward-split protocol), info keys and observation layout: its own state, its goal and the k
    nearest other aircraft, controlled or route traffic (:mod:`freeflight.multi_agent_core`). It plays
    exactly what :func:`freeflight.parallel_env` plays, seed for seed (``reset(seed=a)`` there is
    airspace scenario ``a`` here).

    **Continuous traffic** (``respawn=True``, the default; for training): a flight ends when its
    aircraft reaches its goal, collides (both aircraft of an NMAC) or flies ``max_steps`` env steps.
    Its row then reports an ordinary episode end, ``dones[i]`` True with ``info["terminal_observation"]``
    (what the aircraft saw at the end of the decision, as a single FreeFlightVecEnv gives it) and
    ``info["TimeLimit.truncated"]`` (True for the step limit only), and the aircraft respawns at
    once with a new flight drawn from its airspace's generator: a new start on the boundary (kept 37
    px clear of every aircraft in the air and every route intruder) and a new goal. The airspace and
    its route traffic go on. Every row is therefore a valid single-agent stream for SB3's replay
    buffers: each transition is one aircraft's, and no row ever reports an aircraft that has finished.

    **Scenarios** (queued scenarios, or ``respawn=False``; for evaluation): an airspace plays one
    scenario out, as the PettingZoo env does. A row whose flight has ended waits, with its aircraft
    out of the air (``alive`` False, ``episode_tags`` None, reward 0, ``dones`` False, every outcome
    flag False, ``env_steps`` 0), until the airspace's last flight has ended; then the airspace starts
    its next scenario on every row (without a new ``dones``: a waiting row is not a training stream).
    Finished scenarios are summarised in ``completed_scenarios`` (:class:`ScenarioSummary`).

    **Paired evaluation**: ``queue_scenarios`` takes *flights*, ``(flight seed, options)``, as
    ``evaluate_safety`` hands them: flight ``f`` is aircraft ``f % n_aircraft`` of airspace scenario
    ``f // n_aircraft`` (see :func:`freeflight.multi_agent_flights`). Consecutive flights of one airspace
    scenario with the same options are played together in one airspace; its aircraft whose flights
    were not queued fly too, tagged None. When the queue is empty an airspace goes back to its mode.
    A continuous airspace that finds flights queued when one of its aircraft lands stops respawning
    and starts the queue's next scenario once its last aircraft has landed: a pending seed (SB3
    models seed their env when built) delays the queue, as in ``FreeFlightVecEnv``, but never blocks it.

    Seeding: ``seed(s)`` gives airspace ``j`` the seed ``s + j`` at the next ``reset``; each airspace
    keeps its own generator, seeded as Gymnasium seeds an env. ``set_options`` takes one dict for every
    airspace, or a list with one per row (an airspace reads its first row's).

    :param n_scenarios: airspaces.
    :param n_aircraft: controlled aircraft per airspace.
    :param respawn: continuous traffic (True) or scenarios played out (False).
    :param env_kwargs: the single env's settings (:class:`~freeflight.FreeFlightEnv`; ``n_routes`` counts
        the route intruders, 0 by default; ``observation`` must be ``"knn"``).
    """

    row_name = "per-row"

    action_repeat = Setting()
    max_steps = Setting()
    n_aircraft = Setting()

    def __init__(self, n_scenarios: int, n_aircraft: int = 10, respawn: bool = True, **env_kwargs: Any) -> None:
        if not isinstance(n_scenarios, (int, np.integer)) or isinstance(n_scenarios, (bool, np.bool_)) or n_scenarios < 1:
            raise ValueError(f"n_scenarios must be an int >= 1, got {n_scenarios!r}")
        if not isinstance(respawn, (bool, np.bool_)):
            raise ValueError(f"respawn must be a bool, got {respawn!r}")
        if env_kwargs.get("render_mode") is not None:
            raise ValueError("FreeFlightMultiAgentVecEnv does not render; render freeflight.parallel_env with the same seed")
        env_kwargs.pop("render_mode", None)
        self.settings = MultiAgentSettings.from_kwargs(n_aircraft=n_aircraft, **env_kwargs)
        self.env_kwargs = {"n_aircraft": n_aircraft, **env_kwargs}
        self.n_scenarios = s = int(n_scenarios)
        self.respawn = bool(respawn)
        n = self.settings.n_aircraft
        low, high = observation_bounds(self.settings.n_observed, self.settings.relative_positions)
        self._core = MultiAgentCore(self.settings, s)
        super().__init__(s * n, spaces.Box(low, high, dtype=np.float32), spaces.Discrete(sc.N_ACTIONS))
        self._rngs: list[np.random.Generator | None] = [None] * s
        self.airspace_seeds: list[int | None] = [None] * s
        #: The flight seed of each row's flight (None: not from a seed).
        self.episode_seeds: list[int | None] = [None] * (s * n)
        #: The queue's tag of each row's flight (None: not queued, or the row waits).
        self.episode_tags: list[Any] = [None] * (s * n)
        self.completed_scenarios: list[ScenarioSummary] = []
        self._airspace_tags: list[list[Any]] = [[None] * n for _ in range(s)]
        self._playing_out = np.zeros(s, dtype=bool)
        #: Continuous airspaces that stopped respawning because flights were queued: they start the queue's
        #: next scenario once their last aircraft has landed (and are not summarised).
        self._draining = np.zeros(s, dtype=bool)
        self._queue: deque[tuple[int | None, dict[str, Any] | None, Any]] = deque()
        self._actions = np.zeros(s * n, dtype=np.int64)
        self._started = False

    # ------------------------------------------------------------------ seeds, options and the queue
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Airspace ``j`` gets ``seed + j`` at the next reset; returns each row's airspace seed."""
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        n = self.settings.n_aircraft
        self._seeds = [seed + row // n for row in range(self.num_envs)]
        return self._seeds

    def queue_scenarios(
        self, scenarios: Iterable[tuple[int | None, dict[str, Any] | None]], tags: Iterable[Any] | None = None
    ) -> None:
        """Line up flights ``(flight seed, options)`` for the coming airspace starts, first come first served.

        :param scenarios: the flights: flight seed ``f`` is aircraft ``f % n_aircraft`` of airspace
            scenario ``f // n_aircraft``; seed None flies the next aircraft of an unseeded airspace.
        :param tags: optional label of each flight; ``episode_tags[row]`` tells which one a row flies.
        """
        self._queue.extend(checked_queue(scenarios, tags, noun="flight"))  # all or nothing: a bad flight queues none

    def clear_queue(self) -> None:
        """Drop the flights still waiting in the queue."""
        self._queue.clear()

    @property
    def queued(self) -> int:
        """Flights still waiting in the queue."""
        return len(self._queue)

    def _pop_airspace(self) -> tuple[int | None, dict[str, Any] | None, list[tuple[int, Any]]]:
        """The queue's next airspace: its seed, options, and the (aircraft, tag) of its queued flights."""
        n = self.settings.n_aircraft
        seed, options, tag = self._queue.popleft()
        airspace_seed = None if seed is None else seed // n
        group = [(0 if seed is None else seed % n, tag)]
        while self._queue and len(group) < n:
            next_seed, next_options, next_tag = self._queue[0]
            if (next_seed is None) != (seed is None) or not _same_options(options, next_options):
                break
            aircraft = len(group) if next_seed is None else next_seed % n
            if next_seed is not None and (next_seed // n != airspace_seed or aircraft in dict(group)):
                break
            self._queue.popleft()
            group.append((aircraft, next_tag))
        return airspace_seed, options, group

    def _start_airspace(
        self, airspace: int, seed: int | None, options: dict[str, Any] | None, group: list[tuple[int, Any]] | None = None
    ) -> None:
        if seed is not None or self._rngs[airspace] is None:
            self._rngs[airspace] = seeding.np_random(seed)[0]
        rng = self._rngs[airspace]
        assert rng is not None
        self._core.load_airspace(airspace, draw_airspace_scenario(self.settings, rng, options))
        n = self.settings.n_aircraft
        self.airspace_seeds[airspace] = seed
        tags: list[Any] = [None] * n
        for aircraft, tag in group or []:
            tags[aircraft] = tag
        self._airspace_tags[airspace] = tags
        self._playing_out[airspace] = group is not None or not self.respawn
        self._draining[airspace] = False
        for i in range(n):
            self.episode_seeds[airspace * n + i] = None if seed is None else flight_seed(seed, i, n)
            self.episode_tags[airspace * n + i] = tags[i]

    def _next_airspace(self, airspace: int) -> None:
        if self._queue:
            self._start_airspace(airspace, *self._pop_airspace())
        else:
            self._start_airspace(airspace, None, None)

    def reset(self) -> VecEnvObs:
        n = self.settings.n_aircraft
        for airspace in range(self.n_scenarios):
            seed, options = self._seeds[airspace * n], self._options[airspace * n]
            if seed is not None or options or not self._queue:
                self._start_airspace(airspace, seed, options or None)
            else:
                self._next_airspace(airspace)
        self._reset_seeds()
        self._reset_options()
        self._core.measure()
        self._started = True
        return self._core.observe()

    # ------------------------------------------------------------------ stepping
    def step_async(self, actions: np.ndarray) -> None:
        if not self._started:
            raise RuntimeError("call reset() before step(): the airspaces have no scenario yet")
        self._actions = checked_actions(actions, self.num_envs, " (one per aircraft)")

    def step_wait(self) -> VecEnvStepReturn:
        core = self._core
        flying = core.alive.copy()
        result = core.step(self._actions)
        ended = (result.terminated | result.truncated) & flying
        infos = core.infos(result)
        rewards = (result.goal_part + result.safety_part).astype(np.float32)
        rows = np.flatnonzero(ended)
        if len(rows):
            terminal = core.final_observations(rows)
            truncated = result.truncated
            for j, row in enumerate(rows.tolist()):
                infos[row]["terminal_observation"] = terminal[j]
                infos[row]["TimeLimit.truncated"] = bool(truncated[row])
            core.land(rows)
            self._after_landing(rows)
            core.measure()
        return core.observe(), rewards, ended, infos

    def _after_landing(self, rows: np.ndarray) -> None:
        """Respawn the landed aircraft of continuous airspaces; start the next scenario of airspaces played out."""
        core, n = self._core, self.settings.n_aircraft
        alive = core.airspace_alive()
        for airspace in np.unique(rows // n).tolist():
            landed = rows[rows // n == airspace].tolist()
            if not self._playing_out[airspace] and self._queue:
                self._playing_out[airspace] = self._draining[airspace] = True
            if self._playing_out[airspace]:
                for row in landed:
                    self.episode_tags[row] = None
                if alive[airspace] == 0 and self._draining[airspace]:
                    self._next_airspace(airspace)
                elif alive[airspace] == 0:
                    self.completed_scenarios.append(
                        ScenarioSummary(
                            self.airspace_seeds[airspace], tuple(self._airspace_tags[airspace]),
                            int(core.airspace_t[airspace]), max(1, int(core.largest_cluster[airspace])),
                        )  # fmt: skip
                    )
                    self._next_airspace(airspace)
                continue
            rng = self._rngs[airspace]
            assert rng is not None
            for row in landed:
                in_air = core.alive[airspace * n : (airspace + 1) * n]
                avoid = np.concatenate([core.aircraft_positions(airspace)[in_air], core.intruder_positions(airspace)])
                core.respawn(row, draw_flight(rng, avoid, self.settings.max_steps, self.settings.noise))
                self.episode_seeds[row] = None
                self.episode_tags[row] = None

    # ------------------------------------------------------------------ the rest of the VecEnv API
    @property
    def alive(self) -> np.ndarray:
        """(num_envs,) whether each row's aircraft is in the air (False: it waits for its airspace's next scenario)."""
        return self._core.alive.copy()

    def close(self) -> None:
        return None

    def _rows(self, indices: VecEnvIndices) -> list[int]:
        rows = []
        for index in self._get_indices(indices):
            if not isinstance(index, (int, np.integer)) or isinstance(index, (bool, np.bool_)):
                raise TypeError(f"env indices must be ints, got {index!r}")
            if not -self.num_envs <= index < self.num_envs:
                raise IndexError(f"env index {index} is out of range for {self.num_envs} rows (0..{self.num_envs - 1})")
            rows.append(int(index) % self.num_envs)
        return rows

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """An attribute of each row: a shared setting or space (see :data:`SHARED_ATTRIBUTES`), or the state
        of the row's aircraft or airspace (see :data:`PER_ROW_ATTRIBUTES`)."""
        rows = self._rows(indices)
        n = self.settings.n_aircraft
        if attr_name in PER_ROW_ATTRIBUTES:
            if not self._started:
                raise AttributeError(f"{attr_name!r} is the state of an episode; call reset() first")
            core = self._core
            if attr_name == "scenario":
                return [core.airspace_scenarios[row // n] for row in rows]
            if attr_name == "np_random":
                return [self._rngs[row // n] for row in rows]
            if attr_name == "alive":
                return [bool(core.alive[row]) for row in rows]
            if attr_name in ("intruder_positions", "aircraft_positions"):
                return [getattr(core, attr_name)(row // n) for row in rows]
            return [getattr(core, attr_name)(row) for row in rows]
        if attr_name in SHARED_ATTRIBUTES:
            if attr_name == "render_mode":
                return [None for _ in rows]
            source = self if attr_name in ("settings", "observation_space", "action_space", "n_scenarios") else self.settings
            return [getattr(source, attr_name) for _ in rows]
        raise AttributeError(
            f"FreeFlightMultiAgentVecEnv.get_attr has no {attr_name!r}; it reads the shared settings and spaces "
            f"{list(SHARED_ATTRIBUTES)} and the per-row state {list(PER_ROW_ATTRIBUTES)}"
        )



def _same_options(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    """Whether two flights' options describe the same airspace scenario (arrays compared by value)."""
    a, b = a or {}, b or {}
    if a.keys() != b.keys():
        return False
    return all(np.array_equal(np.asarray(a[key]), np.asarray(b[key])) for key in a)
