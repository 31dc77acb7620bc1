"""Reward adapters: Gymnasium wrappers that bring other safety conventions to the reward-split protocol.

After any of them, ``reward`` is the total and ``info[safety_key]`` the safety part (<= 0: a
positive one raises :class:`~sb3_safedqn.SafetyRewardError` at that step), which is what
:class:`~sb3_safedqn.SafeDQN` reads. Every other SB3 algorithm trains on the
same wrapped env unchanged, so baselines and SafeDQN share one environment.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any, SupportsFloat

import gymnasium as gym

from sb3_safedqn._checks import check_bool, check_key, check_real, is_real
from sb3_safedqn.common.safety import SafetyRewardError


def _finite(value: Any, what: str, info: Mapping[str, Any]) -> float:
    if not is_real(value) or not math.isfinite(float(value)):
        raise SafetyRewardError(f"{what} must be a finite real number, got {value!r}; info keys present: {sorted(info)}")
    return float(value)


def _safety_part(value: float, what: str, info: Mapping[str, Any]) -> float:
    # The protocol's safety part is a penalty: refused here, where the message can name its source,
    # rather than at SafeDQN's replay buffer.
    if value > 0:
        raise SafetyRewardError(
            f"{what} is {value!r}, but the safety part of the reward must be <= 0 (a penalty); "
            f"info keys present: {sorted(info)}"
        )
    return value


class CostToSafetyReward(gym.Wrapper):
    """Safety-Gymnasium style: a cost ``info[cost_key] >= 0`` that is not part of the reward.

    The safety part becomes ``-cost_weight * cost`` and the reward becomes ``reward + safety part``.

    :param env: the env to wrap.
    :param cost_key: the info key of the cost.
    :param cost_weight: w in r_safety = -w * cost (> 0).
    :param safety_key: where to put the safety part.
    """

    def __init__(self, env: gym.Env, cost_key: str = "cost", cost_weight: float = 1.0, safety_key: str = "safety_reward"):
        super().__init__(env)
        self.cost_weight = check_real(cost_weight, "cost_weight", 0.0, low_open=True)
        self.cost_key, self.safety_key = check_key(cost_key, "cost_key"), check_key(safety_key, "safety_key")

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.cost_key not in info:
            raise SafetyRewardError(f"info has no cost under {self.cost_key!r}; keys present: {sorted(info)}")
        cost = _finite(info[self.cost_key], f"info[{self.cost_key!r}]", info)
        if cost < 0:
            raise SafetyRewardError(f"info[{self.cost_key!r}] is a cost and must be >= 0, got {cost}")
        safety = -self.cost_weight * cost
        info = {**info, self.safety_key: safety}
        return obs, float(reward) + safety, terminated, truncated, info


class RewardTermsToSplit(gym.Wrapper):
    """highway-env style: a dict of reward terms in ``info[terms_key]``, combined with weights.

    ``reward = sum_t weights[t] * terms[t]`` (it replaces the env's own reward, which highway-env
    normalises), and the safety part is the sum over ``safety_terms``.

    :param env: the env to wrap.
    :param weights: weight of every term that counts; terms not listed are ignored.
    :param safety_terms: names of the terms that make the safety part.
    :param terms_key: the info key of the dict of terms (``"rewards"`` in highway-env).
    :param safety_key: where to put the safety part.
    """

    def __init__(
        self,
        env: gym.Env,
        weights: Mapping[str, float],
        safety_terms: Iterable[str],
        terms_key: str = "rewards",
        safety_key: str = "safety_reward",
    ):
        super().__init__(env)
        if not isinstance(weights, Mapping):
            raise ValueError(f"weights must be a dict of reward term names to weights, got {weights!r}")
        if isinstance(safety_terms, str) or not isinstance(safety_terms, Iterable):
            # A single name given as a string would otherwise be read as a set of one-letter terms.
            raise ValueError(f"safety_terms must be a list of term names (a string is one name: [{safety_terms!r}]), "
                             f"got {safety_terms!r}")  # fmt: skip
        self.weights = {name: check_real(weight, f"weight of term {name!r}") for name, weight in weights.items()}
        self.safety_terms = frozenset(safety_terms)
        if not self.weights:
            raise ValueError("weights must name at least one reward term")
        missing = self.safety_terms - set(self.weights)
        if missing:
            raise ValueError(f"safety_terms {sorted(missing)} have no weight; weighted terms: {sorted(self.weights)}")
        if not self.safety_terms:
            raise ValueError("safety_terms must name at least one weighted term")
        self.terms_key, self.safety_key = check_key(terms_key, "terms_key"), check_key(safety_key, "safety_key")

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, _, terminated, truncated, info = self.env.step(action)
        terms = info.get(self.terms_key)
        if not isinstance(terms, Mapping):
            raise SafetyRewardError(
                f"info[{self.terms_key!r}] must be a dict of reward terms; info keys present: {sorted(info)}"
            )
        goal = safety = 0.0
        for name, weight in self.weights.items():
            if name not in terms:
                raise SafetyRewardError(
                    f"reward term {name!r} missing from info[{self.terms_key!r}]; terms present: {sorted(terms)}"
                )
            value = weight * _finite(terms[name], f"reward term {name!r}", info)
            if name in self.safety_terms:
                safety += value
            else:
                goal += value
        safety = _safety_part(safety, f"the safety part (the weighted sum of the terms {sorted(self.safety_terms)})", info)
        info = {**info, self.safety_key: safety}
        return obs, goal + safety, terminated, truncated, info


class SplitReward(gym.Wrapper):
    """Any convention: a callable computes the safety part of each step.

    :param env: the env to wrap.
    :param safety_fn: ``safety_fn(observation, action, reward, info) -> float``, the safety part (<= 0).
    :param add_to_reward: True when the env's reward leaves the safety part out (a cost), so the
        reward becomes ``reward + safety part``; False when the env's reward is already the total.
    :param safety_key: where to put the safety part.
    """

    def __init__(
        self,
        env: gym.Env,
        safety_fn: Callable[[Any, Any, float, dict[str, Any]], float],
        add_to_reward: bool = False,
        safety_key: str = "safety_reward",
    ):
        super().__init__(env)
        if not callable(safety_fn):
            raise ValueError(f"safety_fn must be callable, got {type(safety_fn).__name__}")
        self.safety_fn, self.add_to_reward = safety_fn, check_bool(add_to_reward, "add_to_reward")
        self.safety_key = check_key(safety_key, "safety_key")

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        safety = _safety_part(_finite(self.safety_fn(obs, action, float(reward), info), "safety_fn's result", info),
                              "safety_fn's result", info)  # fmt: skip
        info = {**info, self.safety_key: safety}
        total = float(reward) + safety if self.add_to_reward else float(reward)
        return obs, total, terminated, truncated, info
