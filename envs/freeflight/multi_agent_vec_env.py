"""FreeFlightMultiAgentVecEnv: multi-agent free flight as an SB3 VecEnv, one row per aircraft, so that
one shared model (SafeDQN, DQN, PPO) flies every aircraft."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from freeflight.checks import checked_bool, checked_int
from freeflight.multi_agent_core import MultiAgentCore
from freeflight.multi_agent_scenario import MultiAgentSettings, draw_airspace_scenario, draw_flight, flight_seed
from freeflight.settings import Setting
from freeflight.vec_base import FreeFlightRows


class WaitingRowsWarning(UserWarning):
    """A VecEnv whose rows wait for their airspace's next scenario (``respawn=False``): not a training stream."""


#: Why ``respawn=False`` is refused as training data, said once where the VecEnv is built.
WAITING_ROWS = (
    "FreeFlightMultiAgentVecEnv(respawn=False) plays each airspace's scenario out, for evaluation: a row whose "
    "aircraft has landed waits (alive False, reward 0, dones False, env_steps 0) until its airspace's last aircraft "
    "has landed, and then starts the next scenario's flight without a done. Those rows are not a training stream: "
    "an SB3 learner would store their transitions as if they were flown. Train with respawn=True (every row a valid "
    "stream), evaluate with evaluate_safety(model, venv, scenarios=freeflight.multi_agent_flights(...)), or mask "
    "the waiting rows with venv.alive (read before each step)."
)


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


class FreeFlightMultiAgentVecEnv(FreeFlightRows[MultiAgentSettings]):
    """``n_scenarios`` airspaces of ``n_aircraft`` controlled aircraft each, as an SB3 VecEnv with one
    row per aircraft: row ``s * n_aircraft + i`` is aircraft ``i`` of airspace ``s``. Every aircraft
    has the single env's dynamics, actions (``Discrete(9)``), action repeat, rewards (the
    reward-split protocol), info keys and observation layout: its own state, its goal and the k
    nearest other aircraft, controlled or route traffic (:mod:`freeflight.multi_agent_core`), with
    ``neighbour_mask=True`` followed by their mask (``Box`` of ``5k + 8`` values: 1 for each slot that shows
    an aircraft, 0 for padding; the attention observation of :func:`freeflight.parallel_env`). It plays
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
    ``alive`` (read before a step) is the mask of the rows that fly it. SB3's learners cannot skip rows,
    so ``respawn=False`` warns (:class:`WaitingRowsWarning`) that it is no training env.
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
    rows_name = "rows"
    queue_noun = "flight"
    action_rows = " (one per aircraft)"
    per_row_attributes = PER_ROW_ATTRIBUTES
    shared_attributes = SHARED_ATTRIBUTES
    own_attributes = ("settings", "observation_space", "action_space", "n_scenarios")
    render_hint = "render freeflight.parallel_env with the same seed"

    action_repeat = Setting()
    max_steps = Setting()
    n_aircraft = Setting()

    def __init__(self, n_scenarios: int, n_aircraft: int = 10, respawn: bool = True, **env_kwargs: Any) -> None:
        s = checked_int("n_scenarios", n_scenarios, minimum=1)
        self.respawn = checked_bool("respawn", respawn)
        #: Why this VecEnv's rows are no training stream (None: they are). SafeDQN and RobustDQN refuse to learn
        #: on a VecEnv that says so; any other SB3 learner gets the warning.
        self.not_a_training_stream = None if self.respawn else WAITING_ROWS
        if not self.respawn:
            warnings.warn(WAITING_ROWS, WaitingRowsWarning, stacklevel=2)
        kwargs = self._checked_kwargs(env_kwargs)
        settings = MultiAgentSettings.from_kwargs(n_aircraft=n_aircraft, **kwargs)
        self.n_scenarios = s
        n = settings.n_aircraft
        self._core = MultiAgentCore(settings, s)
        super().__init__(s, n, settings, {"n_aircraft": n_aircraft, **kwargs})
        self.airspace_seeds: list[int | None] = [None] * s
        self.completed_scenarios: list[ScenarioSummary] = []
        self._airspace_tags: list[list[Any]] = [[None] * n for _ in range(s)]
        self._playing_out = np.zeros(s, dtype=bool)
        #: Continuous airspaces that stopped respawning because flights were queued: they start the queue's
        #: next scenario once their last aircraft has landed (and are not summarised).
        self._draining = np.zeros(s, dtype=bool)

    # ------------------------------------------------------------------ the queue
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
        playing_out = group is not None or not self.respawn
        scenario = draw_airspace_scenario(self.settings, self._generator(airspace, seed), options)
        self._core.load_airspace(airspace, scenario, track_clusters=playing_out)  # summarised: ScenarioSummary
        n = self.settings.n_aircraft
        self.airspace_seeds[airspace] = seed
        tags: list[Any] = [None] * n
        for aircraft, tag in group or []:
            tags[aircraft] = tag
        self._airspace_tags[airspace] = tags
        self._playing_out[airspace] = playing_out
        self._draining[airspace] = False
        for i in range(n):
            self.episode_seeds[airspace * n + i] = None if seed is None else flight_seed(seed, i, n)
            self.episode_tags[airspace * n + i] = tags[i]

    def _start_unit(self, unit: int, seed: int | None, options: dict[str, Any] | None) -> None:
        self._start_airspace(unit, seed, options)

    def _start_next(self, unit: int) -> None:
        if self._queue:
            self._start_airspace(unit, *self._pop_airspace())
        else:
            self._start_airspace(unit, None, None)

    def _first_observations(self) -> np.ndarray:
        self._core.measure()
        return self._core.observe()

    # ------------------------------------------------------------------ stepping
    def step_wait(self) -> VecEnvStepReturn:
        core = self._core
        flying = core.alive.copy()
        result = core.step(self._actions)
        ended = (result.terminated | result.truncated) & flying
        infos = core.infos(result)
        rewards = (result.goal_part + result.safety_part).astype(np.float32)
        rows = np.flatnonzero(ended)
        if len(rows):
            self._end_episodes(infos, rows, core.final_observations(rows), result.truncated)
            core.land(rows)
            self._after_landing(rows)
            core.measure(np.unique(rows // self.settings.n_aircraft))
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
                    self._start_next(airspace)
                elif alive[airspace] == 0:
                    self.completed_scenarios.append(
                        ScenarioSummary(
                            self.airspace_seeds[airspace], tuple(self._airspace_tags[airspace]),
                            int(core.airspace_t[airspace]), max(1, int(core.largest_cluster[airspace])),
                        )  # fmt: skip
                    )
                    self._start_next(airspace)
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
        """(num_envs,) whether each row's aircraft is in the air (False: it waits for its airspace's next scenario).

        Read before a step, it is the mask of the rows whose transitions that step are flown: the others
        report reward 0, no done and ``env_steps`` 0, and are no training data."""
        return self._core.alive.copy()

    def _row_attribute(self, attr_name: str, rows: list[int]) -> list[Any]:
        core, n = self._core, self.settings.n_aircraft
        if attr_name == "scenario":
            return [core.airspace_scenarios[row // n] for row in rows]
        if attr_name == "np_random":
            return [self._rngs[row // n] for row in rows]
        if attr_name == "alive":
            return [bool(core.alive[row]) for row in rows]
        if attr_name in ("intruder_positions", "aircraft_positions"):  # the state of the row's airspace
            return [getattr(core, attr_name)(row // n) for row in rows]
        return [getattr(core, attr_name)(row) for row in rows]

    def _missing_hint(self, attr_name: str) -> str:
        hint = " (the VecEnv does not record trails: replay the seed in freeflight.parallel_env)"
        return hint if attr_name == "trail" else ""


def _same_options(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    """Whether two flights' options describe the same airspace scenario (arrays compared by value)."""
    a, b = a or {}, b or {}
    if a.keys() != b.keys():
        return False
    return all(np.array_equal(np.asarray(a[key]), np.asarray(b[key])) for key in a)
