"""VecEnv factories for job specs beyond ``freeflight.FreeFlightVecEnv``: each is ``cls(n_envs, **env_kwargs)``."""

from __future__ import annotations

from typing import Any

from freeflight import FreeFlightMultiAgentVecEnv


def aircraft_rows(n_envs: int, n_aircraft: int = 10, **env_kwargs: Any) -> FreeFlightMultiAgentVecEnv:
    """A :class:`~freeflight.FreeFlightMultiAgentVecEnv` with ``n_envs`` rows (``n_envs / n_aircraft``
    airspaces): the ``cls(n_envs, **env_kwargs)`` the jobs build, counted in rows as SB3 counts transitions."""
    if n_envs % n_aircraft:
        raise ValueError(f"n_envs ({n_envs}) must be a multiple of n_aircraft ({n_aircraft}): one row per aircraft")
    return FreeFlightMultiAgentVecEnv(n_envs // n_aircraft, n_aircraft, **env_kwargs)
