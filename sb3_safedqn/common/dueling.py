"""The dueling combination (Wang et al., 2016) and a dueling Q-network for SB3's DQN.

SafeDQN's goal and safety heads are dueling heads; SB3's DQN has none. :class:`DuelingDQNPolicy`
gives DQN the same head on one network, so that a comparison of SafeDQN with DQN can separate the
safety head from the dueling architecture: ``DQN(DuelingDQNPolicy, env)``.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, create_mlp
from stable_baselines3.dqn.policies import DQNPolicy, QNetwork
from torch import nn

#: How the advantages' baseline is taken, per sample: the mean (identifiable, the default) or the max.
DUELING_AGGREGATIONS = ("mean", "max")


def check_dueling_aggregation(aggregation: Any) -> str:
    """``aggregation`` if it is one of :data:`DUELING_AGGREGATIONS`; anything else is a ValueError."""
    if aggregation not in DUELING_AGGREGATIONS:
        raise ValueError(f"dueling_aggregation must be one of {DUELING_AGGREGATIONS}, got {aggregation!r}")
    return aggregation


def dueling_combine(out: th.Tensor, aggregation: str = "mean") -> tuple[th.Tensor, th.Tensor]:
    """Q = V + (A - agg_a A) and V from a head's output ``(..., 1 + n_actions)``: V in column 0, A after it.

    The baseline is taken over each sample's own advantages (the reference code took it over the
    whole batch, which couples the samples of a batch).

    :param out: the head's output.
    :param aggregation: ``"mean"`` or ``"max"``.
    :return: Q-values ``(..., n_actions)`` and state values ``(...)``.
    """
    value, advantage = out[..., 0], out[..., 1:]
    if aggregation == "mean":
        baseline = advantage.mean(dim=-1, keepdim=True)
    else:
        baseline = advantage.max(dim=-1, keepdim=True).values
    return value.unsqueeze(-1) + advantage - baseline, value


class DuelingHead(nn.Module):
    """An MLP trunk and one linear layer giving V and A, combined into Q.

    :param features_dim: input size.
    :param net_arch: hidden layer sizes (may be empty: V and A straight from the features).
    :param activation_fn: activation after each hidden layer.
    :param n_actions: number of actions.
    :param aggregation: ``"mean"`` or ``"max"``.
    """

    def __init__(
        self, features_dim: int, net_arch: list[int], activation_fn: type[nn.Module], n_actions: int, aggregation: str = "mean"
    ) -> None:
        super().__init__()
        self.aggregation = check_dueling_aggregation(aggregation)
        self.trunk = nn.Sequential(*create_mlp(features_dim, -1, net_arch, activation_fn))
        self.value_and_advantage = nn.Linear(net_arch[-1] if net_arch else features_dim, 1 + n_actions)

    def forward(self, features: th.Tensor) -> th.Tensor:
        """:param features: (batch, features_dim). :return: Q-values (batch, n_actions)."""
        return self.values(features)[0]

    def values(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Q-values (batch, n_actions) and state values (batch,)."""
        return dueling_combine(self.value_and_advantage(self.trunk(features)), self.aggregation)


class DuelingQNetwork(QNetwork):
    """SB3's :class:`~stable_baselines3.dqn.policies.QNetwork` with a dueling head in place of its MLP.

    SB3's ``forward`` and ``_predict`` apply ``self.q_net`` to the features, so only the module it
    holds changes.

    :param dueling_aggregation: ``"mean"`` (per sample, default) or ``"max"``.
    Other parameters: as :class:`~stable_baselines3.dqn.policies.QNetwork`'s.
    """

    # SB3's QNetwork types q_net as its nn.Sequential MLP; ours is the DuelingHead, called the same way.
    q_net: DuelingHead  # type: ignore[assignment]

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        dueling_aggregation: str = "mean",
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor, features_dim, net_arch, activation_fn,
                         normalize_images)  # fmt: skip
        self.dueling_aggregation = check_dueling_aggregation(dueling_aggregation)
        # QNetwork.__init__ built its plain MLP (and drew its initial weights from the seeded generator); it is replaced.
        self.q_net = DuelingHead(features_dim, list(self.net_arch), activation_fn, int(action_space.n), dueling_aggregation)

    def state_values(self, obs: th.Tensor) -> th.Tensor:
        """V of the dueling head, (batch,): the network's value of each state."""
        return self.q_net.values(self.extract_features(obs, self.features_extractor))[1]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "dueling_aggregation": self.dueling_aggregation}


class DuelingDQNPolicy(DQNPolicy):
    """SB3's DQN policy with dueling Q-networks (online and target): ``DQN(DuelingDQNPolicy, env)``.

    :param dueling_aggregation: ``"mean"`` (per sample, default) or ``"max"``.
    Other parameters: as :class:`~stable_baselines3.dqn.policies.DQNPolicy`'s (``net_arch`` is the
    dueling head's hidden layers).
    """

    q_net: DuelingQNetwork
    q_net_target: DuelingQNetwork

    def __init__(self, *args: Any, dueling_aggregation: str = "mean", **kwargs: Any) -> None:
        # DQNPolicy.__init__ builds the networks (make_q_net), so the aggregation is set first.
        self.dueling_aggregation = check_dueling_aggregation(dueling_aggregation)
        super().__init__(*args, **kwargs)

    def make_q_net(self) -> DuelingQNetwork:
        # As DQNPolicy.make_q_net, with the dueling network: separate features extractors per network.
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        return DuelingQNetwork(**net_args, dueling_aggregation=self.dueling_aggregation).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "dueling_aggregation": self.dueling_aggregation}
