"""What evaluation can use beyond SB3's VecEnv API: explicit, runtime-checkable protocols.

An env or a wrapper that has these members gets the faster path; anything else still works
through the plain Gymnasium and VecEnv APIs. ``isinstance(obj, Protocol)`` checks that the
members exist (their signatures are the documented contract).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Protocol, runtime_checkable

import numpy as np

#: A paired scenario: the ``(seed, options)`` of one ``reset``.
Scenario = tuple[int, dict[str, Any] | None]


@runtime_checkable
class Predictor(Protocol):
    """Anything with SB3's ``predict``: an SB3 model, a SafeDQN, a hand-written pilot."""

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[Any, Any]: ...


@runtime_checkable
class ScenarioQueue(Protocol):
    """A VecEnv whose sub-envs take their next episodes from a queue of ``(seed, options)`` pairs
    (``freeflight.FreeFlightVecEnv``).

    Contract: ``reset()`` and every automatic reset of a finished sub-env start the next queued
    scenario, first come first served, while the queue lasts, and an episode that did not come from
    the queue is tagged None. Evaluation then keeps every sub-env busy until the queue runs dry,
    instead of playing the scenarios in rounds of ``num_envs``.
    """

    #: ``episode_tags[i]``: the tag of the scenario sub-env ``i`` is playing (None: not from the queue).
    episode_tags: list[Any]
    #: ``episode_seeds[i]``: the seed of the episode sub-env ``i`` is playing.
    episode_seeds: list[int | None]

    def queue_scenarios(
        self, scenarios: Iterable[tuple[int | None, dict[str, Any] | None]], tags: Iterable[Any] | None = None
    ) -> None:
        """Line up scenarios for the coming resets, with an optional tag each."""
        ...

    def clear_queue(self) -> None:
        """Drop every scenario still waiting."""
        ...

    @property
    def queued(self) -> int:
        """Scenarios still waiting in the queue."""
        ...


@runtime_checkable
class CleanDecisions(Protocol):
    """A VecEnv wrapper that already knows its model's decisions on the observations it returned
    (:class:`~sb3_safedqn.attacks.VecAttack`, which scores every clean observation to time its attack).

    Contract: ``model_actions(obs, deterministic)`` returns exactly what
    ``model.predict(obs, deterministic=deterministic)[0]`` returns, for any ``obs``. Evaluation calls
    it instead of ``predict`` when ``model`` is the model being evaluated.
    """

    #: The model whose decisions it caches.
    model: Any

    def model_actions(self, observation: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The model's actions on ``observation``."""
        ...
