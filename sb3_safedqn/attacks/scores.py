"""Score adapters: differentiable per-action scores of a model, for the attacks to take gradients of.

An adapter turns a batch of observations (a float tensor, in the units the model sees) into
``(batch, n_actions)`` scores for a target:

* DQN: Q-values; QR-DQN: the mean over quantiles;
* PPO, A2C, TRPO (discrete actions): the action logits; MaskablePPO: the masked logits;
* any model whose policy has ``q_heads(obs) -> {name: scores}`` (SafeDQN: ``"goal"``,
  ``"safety"``, ``"total"``): the named head. A new multi-head model needs no change here; if
  its policy also has ``q_heads_and_actions(obs) -> (heads, actions)``, the attack takes the
  model's clean actions from the same forward pass.

``register_scores(model_class, fn)`` adds a model class.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import torch as th
from gymnasium import spaces
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.policies import ActorCriticPolicy

#: ``fn(model, obs, target, action_masks) -> (batch, n_actions)`` scores.
ScoreFn = Callable[[BaseAlgorithm, th.Tensor, str, Any], th.Tensor]
#: ``fn(model, obs, action_masks) -> (batch,)`` the model's deterministic actions on clean observations.
ActionFn = Callable[[BaseAlgorithm, th.Tensor, Any], th.Tensor]
#: ``fn(model, obs, target, action_masks) -> (scores, actions)`` both from one forward pass.
ScoresAndActionsFn = Callable[[BaseAlgorithm, th.Tensor, str, Any], tuple[th.Tensor, th.Tensor]]


@dataclass(frozen=True)
class ScoreAdapter:
    """How to attack one model class."""

    scores: ScoreFn
    targets: tuple[str, ...] = ("total",)
    clean_actions: ActionFn | None = None  # default: the policy's deterministic ``_predict``
    uses_action_masks: bool = False
    #: The model's deterministic action is the argmax of its "total" scores (so no second forward pass).
    action_is_argmax: bool = False
    #: Scores and the model's actions from one forward pass, where the model can give both.
    scores_and_actions: ScoresAndActionsFn | None = None

    def clean_scores_and_actions(
        self, model: Any, obs: th.Tensor, target: str, action_masks: Any
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """Targeted scores of clean observations, and the model's actions when they come for free."""
        if self.scores_and_actions is not None:
            return self.scores_and_actions(model, obs, target, action_masks)
        scores = self.scores(model, obs, target, action_masks)
        return scores, scores.argmax(dim=-1) if self.action_is_argmax and target == "total" else None


_REGISTRY: dict[type, ScoreAdapter] = {}


def register_scores(
    model_class: type,
    fn: ScoreFn,
    targets: tuple[str, ...] = ("total",),
    clean_actions: ActionFn | None = None,
    uses_action_masks: bool = False,
    action_is_argmax: bool = False,
) -> None:
    """Teach the attacks a model class.

    :param model_class: an SB3-style algorithm class; subclasses use it too unless they have their own.
    :param fn: ``fn(model, obs, target, action_masks)`` returning differentiable (batch, n_actions) scores.
    :param targets: the targets ``fn`` accepts.
    :param clean_actions: ``fn(model, obs, action_masks)`` returning the model's actions on clean
        observations; by default the policy's deterministic ``_predict``.
    :param uses_action_masks: the env's ``action_masks()`` are fetched and passed along.
    :param action_is_argmax: the model's deterministic action is the argmax of its ``"total"`` scores,
        which saves a forward pass per attacked decision.
    """
    _REGISTRY[model_class] = ScoreAdapter(fn, tuple(targets), clean_actions, uses_action_masks, action_is_argmax)


def supported_models() -> list[str]:
    """Names of the model classes the attacks can score, for error messages and docs."""
    return sorted(cls.__name__ for cls in _REGISTRY) + ["any model whose policy has q_heads() (SafeDQN)"]


def _multi_head_scores(model: BaseAlgorithm, obs: th.Tensor, target: str, action_masks: Any) -> th.Tensor:
    return model.policy.q_heads(obs)[target]  # type: ignore[operator]


def _multi_head_scores_and_actions(
    model: BaseAlgorithm, obs: th.Tensor, target: str, action_masks: Any
) -> tuple[th.Tensor, th.Tensor]:
    # A policy that also offers ``q_heads_and_actions`` (SafeDQN's) gives the heads and its own action in one pass.
    heads, actions = model.policy.q_heads_and_actions(obs)  # type: ignore[operator]
    return heads[target], actions


def find_adapter(model: Any) -> ScoreAdapter:
    """The adapter for ``model``: its own class's, else the multi-head protocol, else the nearest registered base class's.

    :raises TypeError: for an unsupported or continuous-action model, listing the supported ones.
    """
    if not isinstance(getattr(model, "action_space", None), spaces.Discrete):
        raise TypeError(
            f"{type(model).__name__} has action space {getattr(model, 'action_space', None)}; the attacks need a Discrete "
            "action space (their losses are defined on per-action scores). Continuous-action models such as PPO on a "
            f"Box action space, SAC and TD3 are not supported. Supported: {', '.join(supported_models())}"
        )
    cls = type(model)
    if cls in _REGISTRY:
        return _REGISTRY[cls]
    policy = getattr(model, "policy", None)
    if callable(getattr(policy, "q_heads", None)):
        targets = tuple(_head_names(model))
        both = _multi_head_scores_and_actions if callable(getattr(policy, "q_heads_and_actions", None)) else None
        return ScoreAdapter(_multi_head_scores, targets=targets, scores_and_actions=both)
    for base in cls.__mro__[1:]:
        if base in _REGISTRY:
            return _REGISTRY[base]
    raise TypeError(
        f"the attacks cannot score a {cls.__name__}; supported: {', '.join(supported_models())}. "
        "Use sb3_safedqn.attacks.register_scores to add it."
    )


def _head_names(model: Any) -> list[str]:
    space = model.observation_space
    probe = th.zeros((1, *space.shape), device=model.policy.device)
    with th.no_grad():
        return list(model.policy.q_heads(probe))


# ----------------------------------------------------------------------------- built-in adapters
def _q_values(model: BaseAlgorithm, obs: th.Tensor, target: str, action_masks: Any) -> th.Tensor:
    return model.q_net(obs)  # type: ignore[attr-defined]


def _logits(model: BaseAlgorithm, obs: th.Tensor, target: str, action_masks: Any) -> th.Tensor:
    distribution = cast(ActorCriticPolicy, model.policy).get_distribution(obs)  # PPO's and A2C's policies
    if not isinstance(distribution, CategoricalDistribution):
        raise TypeError(
            f"{type(model).__name__}'s policy has a {type(distribution).__name__}; the attacks need categorical actions"
        )
    return distribution.distribution.logits


register_scores(DQN, _q_values, action_is_argmax=True)
register_scores(PPO, _logits, action_is_argmax=True)
register_scores(A2C, _logits, action_is_argmax=True)


def _register_contrib() -> None:
    try:
        from sb3_contrib import QRDQN, TRPO, MaskablePPO
        from sb3_contrib.common.maskable.distributions import MaskableCategoricalDistribution
        from sb3_contrib.common.maskable.policies import MaskableActorCriticPolicy
    except ImportError:  # sb3-contrib is a dependency, but the attacks work without it
        return

    def quantile_means(model: BaseAlgorithm, obs: th.Tensor, target: str, action_masks: Any) -> th.Tensor:
        return model.quantile_net(obs).mean(dim=1)  # type: ignore[attr-defined]

    def masked_logits(model: BaseAlgorithm, obs: th.Tensor, target: str, action_masks: Any) -> th.Tensor:
        distribution = cast(MaskableActorCriticPolicy, model.policy).get_distribution(obs, action_masks=action_masks)
        return cast(MaskableCategoricalDistribution, distribution).distribution.logits  # Discrete actions

    def masked_actions(model: BaseAlgorithm, obs: th.Tensor, action_masks: Any) -> th.Tensor:
        return cast(MaskableActorCriticPolicy, model.policy)._predict(obs, deterministic=True, action_masks=action_masks)

    register_scores(QRDQN, quantile_means, action_is_argmax=True)
    register_scores(TRPO, _logits, action_is_argmax=True)
    register_scores(MaskablePPO, masked_logits, clean_actions=masked_actions, uses_action_masks=True, action_is_argmax=True)


_register_contrib()
