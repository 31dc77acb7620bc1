"""FreeFlight: a Gymnasium air-traffic environment for free-flight conflict resolution.

``import freeflight`` registers ``freeflight/FreeFlight-v0``: random 3-25 routes, "knn" observation
with k = 3 (20 values), a decision every 5 env steps.
"""

from typing import Any

from gymnasium.envs.registration import register

from freeflight.checks import checked_int
from freeflight.env import FreeFlightEnv
from freeflight.multi_agent_scenario import MultiAgentSettings, multi_agent_flights
from freeflight.multi_agent_vec_env import FreeFlightMultiAgentVecEnv
from freeflight.scenario import ACTION_NAMES, Scenario, route_catalogue, validate_n_routes
from freeflight.settings import FreeFlightSettings
from freeflight.vec_env import FreeFlightVecEnv

__all__ = [
    "ACTION_NAMES",
    "FreeFlightEnv",
    "FreeFlightMultiAgentVecEnv",
    "FreeFlightSettings",
    "FreeFlightVecEnv",
    "MultiAgentSettings",
    "Scenario",
    "multi_agent_flights",
    "paired_scenarios",
    "parallel_env",
    "route_catalogue",
]


def parallel_env(n_aircraft: int = 10, n_routes: int | tuple[int, int] = 0, **kwargs: Any) -> Any:
    """Multi-agent FreeFlight as a PettingZoo ``ParallelEnv`` (:class:`freeflight.multi_agent.FreeFlightParallelEnv`;
    needs the ``multiagent`` extra, PettingZoo).

    :param n_aircraft: controlled aircraft, ``"aircraft_0"`` ... ``"aircraft_{n-1}"``.
    :param n_routes: non-cooperative route intruders (0: none), or an inclusive range drawn at each reset.
    :param kwargs: the single env's other settings (:class:`~freeflight.FreeFlightEnv`), and ``render_mode``.
    """
    from freeflight.multi_agent import FreeFlightParallelEnv  # PettingZoo is an optional extra: imported on first use

    return FreeFlightParallelEnv(n_aircraft=n_aircraft, n_routes=n_routes, **kwargs)


def paired_scenarios(n: int, n_routes: int, base_seed: int = 0) -> list[tuple[int, dict[str, Any]]]:
    """The ``(seed, options)`` pairs of a paired evaluation set: every model that resets with them meets the same ``n`` cases.

    :param n: number of scenarios.
    :param n_routes: route count of every scenario.
    :param base_seed: seed of the first scenario; scenario ``i`` is
        ``reset(seed=base_seed + i, options={"n_routes": n_routes})``.
    :raises ValueError: for ``n`` not an int >= 1, ``n_routes`` not an int within 1..25, or
        ``base_seed`` not an int >= 0 (a reset seed).
    """
    n = checked_int("n", n, minimum=1, what=" (the number of scenarios)")
    low, high = validate_n_routes(n_routes)
    if low != high:
        raise ValueError(f"n_routes must be one int (the route count of every scenario), got the range {n_routes!r}")
    base_seed = checked_int("base_seed", base_seed, minimum=0, what=" (reset seeds are non-negative)")
    return [(base_seed + i, {"n_routes": low}) for i in range(n)]


register(id="freeflight/FreeFlight-v0", entry_point="freeflight.env:FreeFlightEnv", kwargs={"n_routes": (3, 25)})
