"""FreeFlight: a Gymnasium air-traffic environment for free-flight conflict resolution.

``import freeflight`` registers ``freeflight/FreeFlight-v0``: random 3-25 routes, "knn" observation
with k = 3 (20 values), a decision every 5 env steps.
"""

from gymnasium.envs.registration import register

from freeflight.env import FreeFlightEnv
from freeflight.scenario import ACTION_NAMES, Scenario, route_catalogue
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
    """
    return [(base_seed + i, {"n_routes": n_routes}) for i in range(n)]


register(id="freeflight/FreeFlight-v0", entry_point="freeflight.env:FreeFlightEnv", kwargs={"n_routes": (3, 25)})
