"""When to attack: every decision, at random with a fixed frequency, or when the model strongly prefers an action."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch as th

from sb3_safedqn._checks import check_real, is_integer


def action_preference(
    scores: th.Tensor, temperature: float = 1.0, action_groups: Sequence[Sequence[int]] | None = None
) -> th.Tensor:
    """p(x) = max softmax(scores / T) - min softmax(scores / T), over actions or over summed action groups.

    Masked actions (score -inf or below -1e7, as MaskablePPO masks them) are left out of the min.
    """
    valid = scores > -1e7
    probabilities = th.softmax(scores / temperature, dim=-1)
    if action_groups is not None:
        probabilities = th.stack([probabilities[:, list(group)].sum(dim=-1) for group in action_groups], dim=-1)
        valid = th.stack([valid[:, list(group)].any(dim=-1) for group in action_groups], dim=-1)
    high = probabilities.max(dim=-1).values
    low = probabilities.masked_fill(~valid, math.inf).min(dim=-1).values
    return high - low


class Timing:
    """Decides, for each env's current observation, whether to attack it."""

    def attack_mask(self, preference: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def preference(self, scores: th.Tensor) -> th.Tensor:
        return action_preference(scores)

    def check_actions(self, n_actions: int) -> None:
        """Raise a ValueError if this timing cannot work with ``n_actions`` discrete actions
        (called when a :class:`~sb3_safedqn.attacks.VecAttack` is built)."""


class Always(Timing):
    """Attack every decision (the paper's "uniform attack at frequency 1")."""

    def attack_mask(self, preference: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.ones(len(preference), dtype=bool)

    def __repr__(self) -> str:
        return "Always()"


class Uniform(Timing):
    """Attack each decision independently with probability ``frequency`` (seeded through the VecAttack).

    :param frequency: in [0, 1].
    """

    def __init__(self, frequency: float) -> None:
        self.frequency = check_real(frequency, "frequency", 0.0, 1.0, meaning="a probability")

    def attack_mask(self, preference: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return rng.random(len(preference)) < self.frequency

    def __repr__(self) -> str:
        return f"Uniform(frequency={self.frequency})"


class StrategicallyTimed(Timing):
    """Lin et al.'s strategically-timed attack: attack when the preference p(x) >= ``beta``.

    :param beta: preference threshold in [0, 1]; larger attacks less often.
    :param temperature: softmax temperature T (the paper: 1).
    :param action_groups: optional groups of action indices whose probabilities are summed before
        max - min (the reference code grouped FreeFlight's actions by heading).
    """

    def __init__(self, beta: float, temperature: float = 1.0, action_groups: Sequence[Sequence[int]] | None = None) -> None:
        self.beta = check_real(beta, "beta", 0.0, 1.0, meaning="a difference of probabilities")
        self.temperature = check_real(temperature, "temperature", 0.0, low_open=True)
        self.action_groups = None if action_groups is None else _action_groups(action_groups)

    def preference(self, scores: th.Tensor) -> th.Tensor:
        return action_preference(scores, self.temperature, self.action_groups)

    def attack_mask(self, preference: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return preference >= self.beta

    def check_actions(self, n_actions: int) -> None:
        if self.action_groups is None:
            return
        outside = sorted({a for group in self.action_groups for a in group if not 0 <= a < n_actions})
        if outside:
            raise ValueError(
                f"action_groups {self.action_groups} name actions {outside}, outside the model's Discrete({n_actions}) "
                f"(indices 0..{n_actions - 1})"
            )

    def __repr__(self) -> str:
        return f"StrategicallyTimed(beta={self.beta}, temperature={self.temperature})"


def _action_groups(action_groups: Sequence[Sequence[int]]) -> list[list[int]]:
    message = f"action_groups must be a non-empty list of non-empty groups of action indices (ints), got {action_groups!r}"
    try:
        groups = [list(group) for group in action_groups]
    except TypeError:
        raise ValueError(message) from None
    valid = all(group and all(is_integer(a) for a in group) for group in groups)
    if isinstance(action_groups, str) or not groups or not valid:
        raise ValueError(message)
    return [[int(a) for a in group] for group in groups]
