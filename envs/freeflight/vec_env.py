"""FreeFlightVecEnv: many FreeFlight envs stepped at once with array operations, as an SB3 VecEnv."""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from freeflight.checks import checked_int
from freeflight.core import FreeFlightCore, draw_scenario
from freeflight.settings import FreeFlightSettings, Setting
from freeflight.vec_base import FreeFlightRows

__all__ = ["PER_ENV_ATTRIBUTES", "SHARED_ATTRIBUTES", "FreeFlightVecEnv"]

#: Per-env state that ``get_attr`` reads from each sub-env, as :class:`~freeflight.FreeFlightEnv` exposes it.
PER_ENV_ATTRIBUTES = ("ownship_state", "intruder_positions", "ownship_steps", "goal", "scenario", "np_random")
#: Attributes every sub-env shares: the settings (with their derived values) and the spaces.
SHARED_ATTRIBUTES = (
    *(f.name for f in fields(FreeFlightSettings)),
    "n_routes_range", "observation_mode", "n_observed", "catalogue",
    "settings", "observation_space", "action_space", "render_mode",
)  # fmt: skip


class FreeFlightVecEnv(FreeFlightRows[FreeFlightSettings]):
    """``n_envs`` FreeFlight envs with the dynamics, rewards, info protocol and auto-reset of
    :class:`~freeflight.FreeFlightEnv`, stepped together with NumPy array operations.

    Both run the same decision loop and rules (:mod:`freeflight.core`). Every sub-env keeps its own random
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

    per_row_attributes = PER_ENV_ATTRIBUTES
    shared_attributes = SHARED_ATTRIBUTES
    render_hint = "render a FreeFlightEnv with the same seed instead"

    action_repeat = Setting()
    max_steps = Setting()

    def __init__(self, n_envs: int, **env_kwargs: Any) -> None:
        n = checked_int("n_envs", n_envs, minimum=1)
        kwargs = self._checked_kwargs(env_kwargs)
        settings = FreeFlightSettings.from_kwargs(**kwargs)
        self._core = FreeFlightCore(settings, n)
        super().__init__(n, 1, settings, kwargs)

    # ------------------------------------------------------------------ episodes
    def _reset_row(self, i: int, seed: int | None, options: dict[str, Any] | None, tag: Any = None) -> None:
        self._core.load(i, draw_scenario(self.settings, self._generator(i, seed), options))
        self.episode_seeds[i] = seed
        self.episode_tags[i] = tag

    def _start_unit(self, unit: int, seed: int | None, options: dict[str, Any] | None) -> None:
        self._reset_row(unit, seed, options)

    def _start_next(self, unit: int) -> None:
        seed, options, tag = self._queue.popleft() if self._queue else (None, None, None)
        self._reset_row(unit, seed, options, tag)

    def _first_observations(self) -> np.ndarray:
        return self._core.observe()

    # ------------------------------------------------------------------ stepping
    def step_wait(self) -> VecEnvStepReturn:
        core = self._core
        result = core.step(self._actions)
        obs = core.observe()
        infos = core.infos(result)
        dones = result.terminated | result.truncated
        finished = np.flatnonzero(dones)
        if len(finished):
            # A finished row's traffic stopped with it: what it sees now is its final observation.
            self._end_episodes(infos, finished, obs[finished], result.truncated)
            for i in finished.tolist():
                self._start_next(i)
            obs[finished] = core.observe(finished)
        rewards = (result.goal_part + result.safety_part).astype(np.float32)
        return obs, rewards, dones, infos

    # ------------------------------------------------------------------ get_attr
    def _row_attribute(self, attr_name: str, rows: list[int]) -> list[Any]:
        core = self._core
        if attr_name == "scenario":
            return [core.scenarios[i] for i in rows]
        if attr_name == "np_random":
            return [self._rngs[i] for i in rows]
        return [getattr(core, attr_name)(i) for i in rows]

    def _missing_hint(self, attr_name: str) -> str:
        return " (FreeFlightVecEnv does not record trails: replay the seed in a FreeFlightEnv)" if attr_name == "trail" else ""
