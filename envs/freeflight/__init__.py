"""FreeFlight: a Gymnasium air-traffic environment for free-flight conflict resolution.

``import freeflight`` registers ``freeflight/FreeFlight-v0``: random 3-25 routes, "knn" observation
with k = 3 (20 values), a decision every 5 env steps.
"""

import numpy as np
from gymnasium.envs.registration import register

from freeflight.env import FreeFlightEnv
from freeflight.scenario import ACTION_NAMES, Scenario, route_catalogue, validate_n_routes
from freeflight.settings import FreeFlightSettings
from freeflight.vec_env import FreeFlightVecEnv

__all__ = [
    "ACTION_NAMES",
    "FreeFlightEnv",
    "FreeFlightSettings",
    "FreeFlightVecEnv",
    "Scenario",
    "paired_scenarios",
    "route_catalogue",
]


def paired_scenarios(n: int, n_routes: int, base_seed: int = 0):
    """The ``(seed, options)`` pairs of a paired evaluation set: every model that resets with them meets the same ``n`` cases.

    :param n: number of scenarios.
    :param n_routes: route count of every scenario.
    :param base_seed: seed of the first scenario; scenario ``i`` is
        ``reset(seed=base_seed + i, options={"n_routes": n_routes})``.
    :raises ValueError: for ``n`` not an int >= 1, ``n_routes`` not an int within 1..25, or
        ``base_seed`` not an int >= 0 (a reset seed).
    """
    if not isinstance(n, (int, np.integer)) or isinstance(n, (bool, np.bool_)) or n < 1:
        raise ValueError(f"n must be an int >= 1 (the number of scenarios), got {n!r}")
    low, high = validate_n_routes(n_routes)
    if low != high:
        raise ValueError(f"n_routes must be one int (the route count of every scenario), got the range {n_routes!r}")
    if not isinstance(base_seed, (int, np.integer)) or isinstance(base_seed, (bool, np.bool_)) or base_seed < 0:
        raise ValueError(f"base_seed must be an int >= 0 (reset seeds are non-negative), got {base_seed!r}")
    n, n_routes, base_seed = int(n), low, int(base_seed)
    return [(base_seed + i, {"n_routes": n_routes}) for i in range(n)]


register(id="freeflight/FreeFlight-v0", entry_point="freeflight.env:FreeFlightEnv", kwargs={"n_routes": (3, 25)})
