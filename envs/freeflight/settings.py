"""FreeFlight's settings, with their defaults and their validation, defined once for every FreeFlight env."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields
from functools import cached_property
from typing import Any, ClassVar

import numpy as np

from freeflight import scenario as sc
from freeflight.scenario import NRoutes

OBSERVATION_MODES = ("knn", "global")
#: The reward settings: each must be a finite real number (not a bool).
REWARD_SETTINGS = ("goal_reward", "collision_penalty", "conflict_penalty", "step_penalty", "progress_reward")
#: The reward settings that are safety rewards, so <= 0 by the reward-split protocol.
SAFETY_REWARD_SETTINGS = ("collision_penalty", "conflict_penalty")


@dataclass(frozen=True)
class FreeFlightSettings:
    """Every setting of a FreeFlight env, validated on construction (``ValueError`` naming the setting).

    The fields are :class:`~freeflight.FreeFlightEnv`'s arguments (``render_mode`` aside), with the
    same defaults; see its docstring for their meaning.
    """

    n_routes: NRoutes = (3, 25)
    observation: str = "knn"
    k_neighbors: int = 3
    action_repeat: int = 5
    max_steps: int = sc.MAX_STEPS
    noise: float = 1.0
    goal_reward: float = 1.0
    collision_penalty: float = -1.0
    conflict_penalty: float = -0.5
    step_penalty: float = -0.0001
    progress_reward: float = 0.0
    relative_positions: bool = False
    route_seed: int = 0
    random_routes: bool = False

    #: The fewest routes an env may fly (the multi-agent settings allow none).
    MIN_ROUTES: ClassVar[int] = 1

    def __post_init__(self) -> None:
        set_field = object.__setattr__  # frozen: normalise the validated values once, here
        low, high = sc.validate_n_routes(self.n_routes, minimum=self.MIN_ROUTES)
        set_field(self, "n_routes", low if low == high else (low, high))
        if self.observation not in OBSERVATION_MODES:
            raise ValueError(f"observation must be one of {OBSERVATION_MODES}, got {self.observation!r}")
        if self.observation == "global" and low != high:
            raise ValueError(
                f"observation='global' lists every intruder, so it needs a fixed int n_routes; got the range {self.n_routes!r}"
            )
        for name in ("k_neighbors", "action_repeat", "max_steps"):
            set_field(self, name, _positive_int(name, getattr(self, name)))
        set_field(self, "route_seed", _int("route_seed", self.route_seed))
        noise = self.noise
        if not (_is_real(noise) and math.isfinite(noise) and noise >= 0):
            raise ValueError(f"noise must be a finite scale >= 0 (0 disables noise, 1 is the paper's), got {noise!r}")
        set_field(self, "noise", float(noise))
        for name in REWARD_SETTINGS:
            value = getattr(self, name)
            if not (_is_real(value) and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number (int or float, not bool), got {value!r}")
            set_field(self, name, float(value))
        for name in SAFETY_REWARD_SETTINGS:
            if getattr(self, name) > 0:
                raise ValueError(
                    f"{name} is a safety reward and must be <= 0 (the reward-split protocol), got {getattr(self, name)}"
                )
        for name in ("relative_positions", "random_routes"):
            value = getattr(self, name)
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{name} must be a bool, got {value!r}")
            set_field(self, name, bool(value))

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> FreeFlightSettings:
        """Build the settings from env keyword arguments; an unknown one is a ``TypeError`` that lists the known ones."""
        unknown = sorted(set(kwargs) - {f.name for f in fields(cls)})
        if unknown:
            raise TypeError(f"unknown FreeFlight setting(s) {unknown}; expected any of {[f.name for f in fields(cls)]}")
        return cls(**kwargs)

    @property
    def n_routes_range(self) -> tuple[int, int]:
        """The inclusive ``(low, high)`` route count drawn at each reset."""
        return sc.validate_n_routes(self.n_routes, minimum=self.MIN_ROUTES)

    @property
    def observation_mode(self) -> str:
        return self.observation

    @property
    def n_observed(self) -> int:
        """Intruders in an observation: ``k_neighbors`` for "knn", the fixed route count for "global"."""
        return self.n_routes_range[0] if self.observation == "global" else self.k_neighbors

    @property
    def fixed_route_count(self) -> int | None:
        """The route count every episode must have ("global"), or None."""
        return self.n_observed if self.observation == "global" else None

    @cached_property
    def catalogue(self) -> np.ndarray:
        """The 25-route catalogue drawn from ``route_seed``."""
        return sc.route_catalogue(self.route_seed)


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _int(name: str, value: Any) -> int:
    if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be an int, got {value!r}")
    return int(value)


def _positive_int(name: str, value: Any) -> int:
    if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return int(value)


class Setting:
    """A read-only attribute of an env that reads its ``settings``: the settings stay the one place each value lives."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        return self if obj is None else getattr(obj.settings, self.name)

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(f"{self.name} is fixed at construction; build a new env to change it")
