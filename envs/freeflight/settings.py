"""FreeFlight's settings, with their defaults and their validation, defined once for every FreeFlight env."""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from freeflight import scenario as sc
from freeflight.checks import checked_bool, checked_finite, checked_int
from freeflight.observation import observation_bounds, observation_size
from freeflight.scenario import NRoutes

if TYPE_CHECKING:
    from typing_extensions import Self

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
    neighbour_mask: bool = False

    #: The fewest routes an env may fly (the multi-agent settings allow none).
    MIN_ROUTES: ClassVar[int] = 1

    def __post_init__(self) -> None:
        set_field = object.__setattr__  # frozen: normalise the validated values once, here
        low, high = sc.validate_n_routes(self.n_routes, minimum=self.MIN_ROUTES)
        set_field(self, "n_routes", low if low == high else (low, high))
        if not isinstance(self.observation, str) or self.observation not in OBSERVATION_MODES:
            raise ValueError(f"observation must be one of {OBSERVATION_MODES}, got {self.observation!r}")
        if self.observation == "global" and low != high:
            raise ValueError(
                f"observation='global' lists every intruder, so it needs a fixed int n_routes; got the range {self.n_routes!r}"
            )
        for name in ("k_neighbors", "action_repeat", "max_steps"):
            set_field(self, name, checked_int(name, getattr(self, name), minimum=1))
        route_seed = checked_int("route_seed", self.route_seed)
        if route_seed < 0:
            raise ValueError(f"route_seed must be an int >= 0 (a generator seed), got {route_seed}")
        set_field(self, "route_seed", route_seed)
        scale = "a finite scale >= 0 (0 disables noise, 1 is the paper's)"
        noise = checked_finite("noise", self.noise, scale)
        if noise < 0:
            raise ValueError(f"noise must be {scale}, got {self.noise!r}")
        set_field(self, "noise", noise)
        for name in REWARD_SETTINGS:
            set_field(self, name, checked_finite(name, getattr(self, name)))
        for name in SAFETY_REWARD_SETTINGS:
            if getattr(self, name) > 0:
                raise ValueError(
                    f"{name} is a safety reward and must be <= 0 (the reward-split protocol), got {getattr(self, name)}"
                )
        for name in ("relative_positions", "random_routes", "neighbour_mask"):
            set_field(self, name, checked_bool(name, getattr(self, name)))

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> Self:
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
    def observation_size(self) -> int:
        """Values in an observation: ``4 * n_observed + 8``, and ``n_observed`` more with the neighbour mask."""
        return observation_size(self.n_observed, self.neighbour_mask)

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The observation space's per-feature ``(low, high)`` (:func:`freeflight.observation.observation_bounds`)."""
        return observation_bounds(self.n_observed, self.relative_positions, self.neighbour_mask)

    @property
    def fixed_route_count(self) -> int | None:
        """The route count every episode must have ("global"), or None."""
        return self.n_observed if self.observation == "global" else None

    @cached_property
    def catalogue(self) -> np.ndarray:
        """The 25-route catalogue drawn from ``route_seed``."""
        return sc.route_catalogue(self.route_seed)


class Setting:
    """A read-only attribute of an env that reads its ``settings``: the settings stay the one place each value lives."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        return self if obj is None else getattr(obj.settings, self.name)

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(f"{self.name} is fixed at construction; build a new env to change it")
