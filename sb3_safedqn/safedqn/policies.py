"""SafeDQN policies: a goal and a safety dueling Q-network, and the safety-threshold rule in ``_predict``."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, FlattenExtractor, NatureCNN
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_safedqn._checks import check_bool, is_integer
from sb3_safedqn.common.dueling import check_dueling_aggregation, dueling_combine
from sb3_safedqn.common.safety import (
    DEFAULT_THRESHOLD,
    GOAL,
    SAFETY,
    SafeDecision,
    ThresholdRule,
    ThresholdSpec,
    safe_actions,
    safe_greedy,
)  # fmt: skip
from sb3_safedqn.common.torch_layers import StackedLinear, StackedMLP, stacked_affine
from sb3_safedqn.robust.selection import WorstCaseDecision, WorstCaseSafety, check_robust_selection

SAFETY_HEAD_INITS = ("auto", "zeros", "uniform")


class SafeQValues(NamedTuple):
    """Both heads' outputs for a batch of observations."""

    q_goal: th.Tensor  # (batch, n_actions)
    q_safety: th.Tensor  # (batch, n_actions)
    goal_value: th.Tensor  # (batch,): V of the goal dueling head
    safety_value: th.Tensor  # (batch,): V of the safety dueling head, the state's safety value


class SafeQNetwork(BasePolicy):
    """The goal and safety dueling Q-networks, stored as stacked weights.

    Without ``shared_trunk`` the two are separate networks, as in the paper; with it, one trunk
    feeds two dueling heads. Each head is ``Q = V + (A - agg_a A)`` with ``agg`` the per-sample
    mean (default) or max of the advantages.

    :param observation_space: observation space.
    :param action_space: a Discrete action space.
    :param features_extractor: the goal network's features extractor (shared with the safety one
        when ``safety_features_extractor`` is None).
    :param features_dim: its output size.
    :param safety_features_extractor: the safety network's own extractor, when it has parameters.
    :param net_arch: hidden layer sizes of each trunk.
    :param activation_fn: activation function.
    :param residual: residual hidden layers (the paper's).
    :param shared_trunk: one trunk for both heads.
    :param dueling_aggregation: ``"mean"`` or ``"max"``.
    :param safety_threshold: the rule ``_predict`` applies: a spec, or the policy's
        :class:`~sb3_safedqn.common.safety.ThresholdRule` object, which the online and target
        networks then share.
    :param normalize_images: divide image observations by 255.
    :param fused: compute both networks with batched matmuls (same results as one at a time).
    """

    action_space: spaces.Discrete

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        safety_features_extractor: BaseFeaturesExtractor | None = None,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        residual: bool = False,
        shared_trunk: bool = False,
        dueling_aggregation: str = "mean",
        safety_threshold: ThresholdSpec | ThresholdRule = DEFAULT_THRESHOLD,
        normalize_images: bool = True,
        fused: bool = True,
    ) -> None:
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        self.safety_features_extractor = safety_features_extractor
        self.net_arch = [128, 64, 32] if net_arch is None else list(net_arch)
        self.activation_fn = activation_fn
        self.features_dim = features_dim
        self.residual = residual
        self.shared_trunk = shared_trunk
        self.dueling_aggregation = dueling_aggregation
        self.fused = fused
        self.threshold = safety_threshold if isinstance(safety_threshold, ThresholdRule) else ThresholdRule(safety_threshold)
        self.n_trunks = 1 if shared_trunk else 2
        box = isinstance(observation_space, spaces.Box) and not is_image_space(observation_space)
        self._flattens = box and type(features_extractor) is FlattenExtractor and safety_features_extractor is None
        self.trunk = StackedMLP(self.n_trunks, features_dim, self.net_arch, activation_fn, residual)
        # One stacked layer gives both heads' value (column 0) and advantages (columns 1..n).
        self.heads = StackedLinear(2, self.trunk.out_features, 1 + int(action_space.n))

    def _stacked_features(self, obs: PyTorchObs) -> th.Tensor:
        if self._flattens and isinstance(obs, th.Tensor) and obs.dtype == th.float32 and obs.dim() == 2:
            # What extract_features does here (a float32 batch needs no preprocessing, and flattening a
            # (batch, n) batch returns it), without its three nested calls: this runs at every decision.
            features = obs
        else:
            features = self.extract_features(obs, self.features_extractor)
        if self.safety_features_extractor is not None:
            return th.stack([features, self.extract_features(obs, self.safety_features_extractor)])
        return features.unsqueeze(0).expand(self.n_trunks, -1, -1)

    def stacked_q_values(self, obs: PyTorchObs, fused: bool | None = None) -> tuple[th.Tensor, th.Tensor]:
        """Both heads' Q-values and state values, stacked along a first axis indexed by ``GOAL`` and ``SAFETY``.

        :param obs: a batch of preprocessed observations.
        :param fused: override the network's ``fused`` setting (the per-member path is the reference).
        :return: Q-values (2, batch, n_actions) and state values (2, batch).
        """
        features = self._stacked_features(obs)
        if self.fused if fused is None else fused:
            latent = self.trunk(features)
            if self.n_trunks == 1:
                latent = latent.expand(2, -1, -1)
            out = stacked_affine(latent, self.heads.weight, self.heads.bias)  # as self.heads(latent), without the module call
        else:
            outs = []
            for head in (GOAL, SAFETY):
                trunk = head if self.n_trunks == 2 else 0
                outs.append(self.heads.forward_member(self.trunk.forward_member(features[trunk], trunk), head))
            out = th.stack(outs)
        return self._dueling(out)

    def _dueling(self, out: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Q = V + (A - agg_a A) from the heads' output (..., 1 + n_actions), and V."""
        return dueling_combine(out, self.dueling_aggregation)

    def paired_q_values(self, other: SafeQNetwork, obs: PyTorchObs, fused: bool | None = None) -> tuple[th.Tensor, th.Tensor]:
        """``self.stacked_q_values(obs)[0]`` and ``other.stacked_q_values(obs)[0]``, from one batched pass over both.

        The joint bootstrap evaluates the online and the target network on the same next
        observations; their four members (two heads each) run as one stacked network, which gives
        the same values as two passes, at the cost of one. Networks that share a trunk, are not
        fused, or extract features with parameters (so that their features differ) take two passes.

        :param other: a network of the same shape (the target of this one).
        """
        pairable = self._flattens and other._flattens and self.n_trunks == 2 == other.n_trunks
        same = self.dueling_aggregation == other.dueling_aggregation and self.trunk.residual == other.trunk.residual
        if not (pairable and same and (self.fused and other.fused if fused is None else fused)):
            return self.stacked_q_values(obs, fused)[0], other.stacked_q_values(obs, fused)[0]
        features = self._stacked_features(obs)  # (2, batch, features): one batch, seen by both trunks
        latent = self.trunk.forward_with(other.trunk, features[:1].expand(4, -1, -1))
        weight, bias = th.cat([self.heads.weight, other.heads.weight]), th.cat([self.heads.bias, other.heads.bias])  # type: ignore[list-item]
        q, _ = self._dueling(stacked_affine(latent, weight, bias))
        return q[:2], q[2:]

    def q_values(self, obs: PyTorchObs, fused: bool | None = None) -> SafeQValues:
        """Both heads' Q-values and state values.

        :param obs: a batch of preprocessed observations.
        :param fused: override the network's ``fused`` setting (the per-member path is the reference).
        """
        q, value = self.stacked_q_values(obs, fused)
        return SafeQValues(q[GOAL], q[SAFETY], value[GOAL], value[SAFETY])

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        """Q_total = Q_goal + Q_safety, for evaluation only.

        :raises TypeError: when called to train (training mode with gradients): that is SB3's
            ``DQN.train``, which would fit Q_goal + Q_safety to the total reward with a max
            bootstrap, leaving the heads meaningless for the safety rule that acts. SafeDQN trains
            each head on its own reward (``safe_td_losses``), never through ``forward``.
        """
        if self.training and th.is_grad_enabled():
            raise TypeError(
                "a SafeQNetwork cannot be trained through forward() (Q_goal + Q_safety): this is what DQN.train does "
                "when a SafeDQN model was loaded with DQN.load or built as DQN(SafeDQNPolicy, ...). "
                "Train it with sb3_safedqn.SafeDQN (SafeDQN.load); DQN.load is fine for predict and evaluation."
            )
        q, _ = self.stacked_q_values(obs)
        return q[GOAL] + q[SAFETY]

    def decide(self, obs: PyTorchObs) -> tuple[SafeDecision, SafeQValues]:
        """The safety-threshold rule on a batch of observations, with the Q-values it used."""
        values = self.q_values(obs)
        return safe_greedy(values.q_goal, values.q_safety, self.threshold), values

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        # The rule's actions alone: ``decide`` also builds the masks and statistics ``explain`` reports.
        q, _ = self.stacked_q_values(observation)
        return safe_actions(q[GOAL], q[SAFETY], self.threshold)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                features_dim=self.features_dim,
                activation_fn=self.activation_fn,
                features_extractor=self.features_extractor,
                safety_features_extractor=self.safety_features_extractor,
                residual=self.residual,
                shared_trunk=self.shared_trunk,
                dueling_aggregation=self.dueling_aggregation,
                safety_threshold=self.threshold.spec,
                fused=self.fused,
            )
        )
        return data


def _warn_if_unreachable(rule: ThresholdRule) -> None:
    """Warn about a fixed threshold above 0, which no safety value reaches under the reward-split protocol."""
    if rule.kind == "fixed" and rule.parameter > 0:
        warnings.warn(
            f"safety_threshold={rule.parameter!r} is above 0, but safety values are sums of safety rewards <= 0: "
            "no action will count as safe, and SafeDQN will act by argmax Q_safety alone. A fixed threshold is a "
            "safety value (<= 0), for instance -0.1",
            stacklevel=3,
        )


class SafeDQNPolicy(BasePolicy):
    """Policy of :class:`~sb3_safedqn.SafeDQN`: online and target :class:`SafeQNetwork`, one optimizer for both heads.

    ``predict`` and ``_predict`` act by the safety-threshold rule, so ``model.predict``,
    ``evaluate_policy`` and ``EvalCallback`` all do. ``q_heads`` exposes the named heads to the
    attacks. The policy owns the rule: one :class:`~sb3_safedqn.common.safety.ThresholdRule`,
    ``threshold_rule``, shared by both networks, and the largest safety penalty seen in training
    (the buffer ``largest_safety_penalty``, saved with the weights), which the ``p%`` margins read.

    :param observation_space: observation space.
    :param action_space: a Discrete action space.
    :param lr_schedule: learning-rate schedule.
    :param net_arch: hidden layer sizes of each network (default ``[128, 64, 32]``, the paper's;
        ``[]`` for ``NatureCNN``).
    :param activation_fn: activation function.
    :param features_extractor_class: features extractor class.
    :param features_extractor_kwargs: its keyword arguments.
    :param normalize_images: divide image observations by 255.
    :param optimizer_class: optimizer (Adam by default).
    :param optimizer_kwargs: its keyword arguments, learning rate excluded.
    :param residual: residual hidden layers, as in the paper.
    :param shared_trunk: one trunk with two dueling heads instead of two networks.
    :param dueling_aggregation: ``"mean"`` (per sample, default) or ``"max"`` (the paper's equation).
    :param safety_threshold: set by :class:`~sb3_safedqn.SafeDQN` from its own parameter.
    :param fused: evaluate both networks with batched matmuls.
    :param safety_head_init: ``"zeros"``: the safety head's output layer starts at zero, so Q_safety
        is exactly 0 for every action until a safety penalty is learned (an indifferent start, which
        the margin rules assume); ``"uniform"``: PyTorch's default, as for every other layer;
        ``"auto"`` (default): ``"zeros"`` with a margin rule, ``"uniform"`` otherwise (so the other
        rules train as they did before the margin rules existed).
    :param robust_selection: act by the worst-case safety rule over this l-inf radius (a number, or
        a :class:`~sb3_safedqn.robust.WorstCaseSafety`); None (default): the safety rule itself.
        Set by :class:`~sb3_safedqn.SafeDQN` from its own parameter.
    """

    # Buffers (register_buffer in __init__), saved with the weights.
    largest_safety_penalty: th.Tensor
    safety_reward_scale: th.Tensor

    q_net: SafeQNetwork
    q_net_target: SafeQNetwork

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        residual: bool = False,
        shared_trunk: bool = False,
        dueling_aggregation: str = "mean",
        safety_threshold: ThresholdSpec = DEFAULT_THRESHOLD,
        fused: bool = True,
        safety_head_init: str = "auto",
        robust_selection: float | WorstCaseSafety | None = None,
    ) -> None:
        if not isinstance(action_space, spaces.Discrete):
            raise ValueError(f"SafeDQNPolicy needs a Discrete action space (one Q-value per action), got {action_space}")
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
        )
        if net_arch is None:
            net_arch = [] if features_extractor_class == NatureCNN else [128, 64, 32]
        if not isinstance(net_arch, (list, tuple)) or not all(is_integer(n) and n > 0 for n in net_arch):
            raise ValueError(f"net_arch must be a list of positive layer sizes, got {net_arch!r}")
        check_dueling_aggregation(dueling_aggregation)
        if safety_head_init not in SAFETY_HEAD_INITS:
            raise ValueError(f"safety_head_init must be one of {SAFETY_HEAD_INITS}, got {safety_head_init!r}")
        self.safety_head_init = safety_head_init
        self.threshold_rule = ThresholdRule(safety_threshold)
        _warn_if_unreachable(self.threshold_rule)
        # The largest safety penalty seen in training, saved with the weights (the "p%" margins are relative to it),
        # and the scale from the env's reward units to the head's (VecNormalize's), which the margins are applied in.
        self.register_buffer("largest_safety_penalty", th.zeros((), dtype=th.float32))
        self.register_buffer("safety_reward_scale", th.ones((), dtype=th.float32))
        self.net_arch = [int(n) for n in net_arch]
        self.activation_fn = activation_fn
        self.residual = check_bool(residual, "residual")
        self.shared_trunk = check_bool(shared_trunk, "shared_trunk")
        self.dueling_aggregation = dueling_aggregation
        self.fused = check_bool(fused, "fused")
        self._build(lr_schedule)
        self.robust_selection: WorstCaseSafety | None = None
        self.set_robust_selection(robust_selection)

    def _build(self, lr_schedule: Schedule) -> None:
        self.q_net = self.make_q_net()
        init = self.safety_head_init
        if init == "zeros" or init == "auto" and self.threshold_rule.is_margin:
            # After the default draw, so that every other parameter is what it would have been.
            with th.no_grad():
                self.q_net.heads.weight[SAFETY].zero_()
                self.q_net.heads.bias[SAFETY].zero_()  # type: ignore[index]
        self.q_net_target = self.make_q_net()
        self.q_net_target.load_state_dict(self.q_net.state_dict())
        self.q_net_target.set_training_mode(False)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.q_net.parameters(), lr=lr_schedule(1), **_with_fused_adam(self.optimizer_class, self.optimizer_kwargs)
        )

    def make_q_net(self) -> SafeQNetwork:
        features_extractor = self.make_features_extractor()
        has_parameters = any(True for _ in features_extractor.parameters())
        # Two separate networks need two extractors, unless the extractor is a parameter-free reshape.
        safety_extractor = self.make_features_extractor() if has_parameters and not self.shared_trunk else None
        return SafeQNetwork(
            self.observation_space,
            self.action_space,  # type: ignore[arg-type]
            features_extractor=features_extractor,
            features_dim=features_extractor.features_dim,
            safety_features_extractor=safety_extractor,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            residual=self.residual,
            shared_trunk=self.shared_trunk,
            dueling_aggregation=self.dueling_aggregation,
            safety_threshold=self.threshold_rule,
            normalize_images=self.normalize_images,
            fused=self.fused,
        ).to(self.device)

    def set_training_mode(self, mode: bool) -> None:
        """Put the online network in training or evaluation mode; the target network stays in evaluation mode.

        As DQNPolicy.set_training_mode does, and it halves the modules flipped at every switch
        between acting and training.
        """
        self.q_net.set_training_mode(mode)
        self.training = mode

    @property
    def safety_threshold(self) -> ThresholdSpec:
        """The spec of the safety rule (``threshold_rule.spec``)."""
        return self.threshold_rule.spec

    def set_safety_threshold(self, spec: ThresholdSpec) -> None:
        """Change the safety rule in place: the online and target networks share it (validated first)."""
        if self.robust_selection is not None:
            self.robust_selection.check(self.q_net, ThresholdRule(spec))
        self.threshold_rule.set(spec)
        _warn_if_unreachable(self.threshold_rule)

    def set_robust_selection(self, value: float | WorstCaseSafety | None) -> None:
        """Act by the worst-case safety rule over this radius (or rule object), or, with None, by the safety rule.

        :raises TypeError: for anything but None, a number or a :class:`~sb3_safedqn.robust.WorstCaseSafety`.
        :raises ValueError: for a negative radius, a callable threshold, or a network the bounds do not cover.
        """
        rule = check_robust_selection(value)
        if rule is not None:
            rule.check(self.q_net, self.threshold_rule)
        self.robust_selection = rule

    def select(self, obs: PyTorchObs, q_goal: th.Tensor, q_safety: th.Tensor, q_total: th.Tensor | None = None) -> th.Tensor:
        """The actions of the rule the policy acts by, from the heads' Q-values at ``obs``: the safety rule, or the
        worst-case rule when ``robust_selection`` is set."""
        if self.robust_selection is None:
            return safe_actions(q_goal, q_safety, self.threshold_rule, q_total)
        return self.robust_selection.decide(self.q_net, obs, q_goal, q_safety).actions  # type: ignore[arg-type]

    def worst_case(self, obs: PyTorchObs, values: SafeQValues) -> WorstCaseDecision | None:
        """The worst-case rule's decision (bounds, safe set, actions) at ``obs``, or None without ``robust_selection``."""
        if self.robust_selection is None:
            return None
        return self.robust_selection.decide(self.q_net, obs, values.q_goal, values.q_safety)  # type: ignore[arg-type]

    def safe_set(self, obs: PyTorchObs) -> th.Tensor:
        """The (batch, n_actions) safe set of the rule the policy acts by (the worst-case one when it is set)."""
        decision, values = self.decide(obs)
        worst = self.worst_case(obs, values)
        return decision.safe_mask if worst is None else worst.safe

    def observe_safety_penalty(self, penalty: float) -> None:
        """Record a safety penalty (-safety reward) seen in training; the scale of the ``p%`` margins is the largest."""
        penalty = float(np.float32(penalty))  # as the saved buffer holds it, so a loaded policy decides alike
        if penalty > self.threshold_rule.penalty_scale:
            self.largest_safety_penalty.fill_(penalty)
            self.threshold_rule.penalty_scale = penalty

    def set_safety_reward_scale(self, scale: float) -> None:
        """Record the factor from the env's safety rewards to those the head learns (``VecNormalize``'s reward
        scale; 1 without reward normalisation): the margins of the safety rule are applied in the head's units."""
        scale = float(np.float32(scale))
        if scale != self.threshold_rule.reward_scale:
            self.safety_reward_scale.fill_(scale)
            self.threshold_rule.reward_scale = scale

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False) -> Any:
        # Files saved before the penalty scale (or the reward scale) existed have no entry for it: no penalty
        # recorded, rewards not normalised.
        defaults = {
            "largest_safety_penalty": th.zeros((), dtype=th.float32),
            "safety_reward_scale": th.ones((), dtype=th.float32),
        }
        state_dict = {**{k: v for k, v in defaults.items() if k not in state_dict}, **state_dict}
        result = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self.threshold_rule.penalty_scale = float(self.largest_safety_penalty)
        self.threshold_rule.reward_scale = float(self.safety_reward_scale)
        return result

    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        if self.robust_selection is None:
            return self.q_net._predict(obs, deterministic=deterministic)
        q, _ = self.q_net.stacked_q_values(obs)
        return self.select(obs, q[GOAL], q[SAFETY])

    def decide(self, obs: PyTorchObs) -> tuple[SafeDecision, SafeQValues]:
        """The safety rule on a batch of preprocessed observations, with the Q-values behind it."""
        return self.q_net.decide(obs)

    def q_heads(self, obs: PyTorchObs) -> dict[str, th.Tensor]:
        """Differentiable per-action scores of each named head: ``"goal"``, ``"safety"`` and ``"total"``.

        This is the multi-head protocol the attacks use: any policy with a ``q_heads`` method can
        be attacked head by head.
        """
        q, _ = self.q_net.stacked_q_values(obs)
        return {"goal": q[GOAL], "safety": q[SAFETY], "total": q[GOAL] + q[SAFETY]}

    def q_heads_and_actions(self, obs: PyTorchObs) -> tuple[dict[str, th.Tensor], th.Tensor]:
        """``q_heads`` and the actions of the rule the policy acts by (the worst-case one when it is set), from one
        forward pass (the attacks' timing uses both, and reuse the actions for the rows they leave alone)."""
        q, _ = self.q_net.stacked_q_values(obs)
        q_goal, q_safety = q[GOAL], q[SAFETY]
        q_total = q_goal + q_safety
        return {"goal": q_goal, "safety": q_safety, "total": q_total}, self.select(obs, q_goal, q_safety)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                lr_schedule=self._dummy_schedule,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
                residual=self.residual,
                shared_trunk=self.shared_trunk,
                dueling_aggregation=self.dueling_aggregation,
                safety_threshold=self.threshold_rule.spec,
                fused=self.fused,
                safety_head_init=self.safety_head_init,
                robust_selection=self.robust_selection,
            )
        )
        return data


MlpPolicy = SafeDQNPolicy


def _with_fused_adam(optimizer_class: type[th.optim.Optimizer], optimizer_kwargs: dict[str, Any]) -> dict[str, Any]:
    """Adam's fused kernel by default: on these small networks the per-tensor loop of the default
    implementation costs more than the forward pass (the fused step is about 3x faster on CPU).

    Left alone when the optimizer is not Adam/AdamW, or when the user chose ``fused``,
    ``foreach`` or ``differentiable`` themselves. The saved ``optimizer_kwargs`` stay the user's.
    """
    chosen = {"fused", "foreach", "differentiable"} & set(optimizer_kwargs)
    if optimizer_class not in (th.optim.Adam, th.optim.AdamW) or chosen:
        return dict(optimizer_kwargs)
    return {**optimizer_kwargs, "fused": True}


class CnnPolicy(SafeDQNPolicy):
    """SafeDQN policy with NatureCNN features extractors (one per network unless ``shared_trunk``).

    Takes :class:`SafeDQNPolicy`'s keyword arguments; only the default extractor differs.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


class MultiInputPolicy(SafeDQNPolicy):
    """SafeDQN policy for Dict observation spaces (CombinedExtractor).

    Takes :class:`SafeDQNPolicy`'s keyword arguments; only the default extractor differs.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )
