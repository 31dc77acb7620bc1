"""Stacked layers: several independent networks evaluated with one batched matmul per layer.

SafeDQN's goal and safety networks have the same shape, so their weights are stored stacked,
``(n_members, in, out)``, and one ``baddbmm`` computes a layer for both. The per-member path
(``fused=False``) computes the same function one member at a time with ordinary matmuls; the
tests check that both give the same outputs and gradients.
"""

from __future__ import annotations

import math
from typing import cast

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn


class StackedLinear(nn.Module):
    """``n_members`` independent ``nn.Linear(in_features, out_features)`` layers with stacked weights.

    Each member is initialised as ``nn.Linear`` is (uniform in +-1/sqrt(in_features)).

    :param n_members: number of independent layers.
    :param in_features: input size.
    :param out_features: output size.
    :param bias: whether the layers have a bias.
    """

    def __init__(self, n_members: int, in_features: int, out_features: int, bias: bool = True) -> None:
        super().__init__()
        self.n_members, self.in_features, self.out_features = n_members, in_features, out_features
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.in_features) if self.in_features > 0 else 0.0
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: (n_members, batch, in_features). :return: (n_members, batch, out_features)."""
        return stacked_affine(x, self.weight, self.bias)

    def forward_member(self, x: th.Tensor, member: int) -> th.Tensor:
        """One member alone: :param x: (batch, in_features). :return: (batch, out_features)."""
        if self.bias is None:
            return x @ self.weight[member]
        return th.addmm(self.bias[member, 0], x, self.weight[member])

    def extra_repr(self) -> str:
        return f"n_members={self.n_members}, in_features={self.in_features}, out_features={self.out_features}"


def stacked_affine(x: th.Tensor, weight: th.Tensor, bias: th.Tensor | None) -> th.Tensor:
    """``x @ weight + bias`` member by member: (n_members, batch, in) -> (n_members, batch, out)."""
    return th.bmm(x, weight) if bias is None else th.baddbmm(bias, x, weight)


class StackedMLP(nn.Module):
    """``n_members`` independent MLPs of the same shape, optionally with residual connections.

    A residual layer computes ``act(W x + b) + P x``, where ``P`` is the identity when the sizes
    match and a learned bias-free projection otherwise.

    :param n_members: number of independent networks.
    :param in_features: input size.
    :param net_arch: hidden layer sizes.
    :param activation_fn: activation after each hidden layer.
    :param residual: add the residual connections.
    """

    def __init__(
        self, n_members: int, in_features: int, net_arch: list[int], activation_fn: type[nn.Module], residual: bool
    ) -> None:
        super().__init__()
        self.residual = residual
        self.layers = nn.ModuleList()
        self.activation = activation_fn()
        sizes = [in_features, *net_arch]
        for size_in, size_out in zip(sizes[:-1], sizes[1:], strict=False):
            self.layers.append(StackedLinear(n_members, size_in, size_out))
        # Projections only where a residual layer changes size; elsewhere the skip is the identity.
        self.projections = nn.ModuleDict(
            {
                str(i): StackedLinear(n_members, size_in, size_out, bias=False)
                for i, (size_in, size_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=False))
                if residual and size_in != size_out
            }
        )
        self.out_features = sizes[-1]
        self._skips: list[StackedLinear | None] = []
        for i in range(len(self.layers)):
            projection = self.projections[str(i)] if str(i) in self.projections else None  # noqa: SIM401
            self._skips.append(cast("StackedLinear | None", projection))
        self._relu = activation_fn is nn.ReLU  # then th.relu: the module's function, without its call machinery

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: (n_members, batch, in_features)."""
        # The layers are applied through their tensors rather than their modules: the forward of
        # acting and of every TD target runs this loop, and at these sizes a module call costs as much
        # as the matmul. Same operations, so the same outputs and gradients.
        for layer, projection in zip(cast("list[StackedLinear]", self.layers), self._skips, strict=True):
            affine = stacked_affine(x, layer.weight, layer.bias)
            hidden = th.relu(affine) if self._relu else self.activation(affine)
            if self.residual:
                hidden = hidden + (stacked_affine(x, projection.weight, None) if projection is not None else x)
            x = hidden
        return x

    def forward_with(self, other: StackedMLP, x: th.Tensor) -> th.Tensor:
        """This network's members and ``other``'s (an MLP of the same shape) in one batched pass.

        The members are independent, so this gives the values two separate calls give (the same
        operations, member by member), at the cost of one call.

        :param x: (both networks' members, batch, in_features), this network's members first.
        :return: both networks' outputs, this network's members first.
        """
        layers, other_layers = cast("list[StackedLinear]", self.layers), cast("list[StackedLinear]", other.layers)
        for mine, theirs, skip, other_skip in zip(layers, other_layers, self._skips, other._skips, strict=True):
            # ``other`` has this network's shape: its layers have biases and projections where this one's have.
            bias = None if mine.bias is None else th.cat([mine.bias, cast(th.Tensor, theirs.bias)])
            affine = stacked_affine(x, th.cat([mine.weight, theirs.weight]), bias)
            hidden = th.relu(affine) if self._relu else self.activation(affine)
            if self.residual:
                projected = (
                    stacked_affine(x, th.cat([skip.weight, cast(StackedLinear, other_skip).weight]), None)
                    if skip is not None
                    else x
                )
                hidden = hidden + projected
            x = hidden
        return x

    def forward_member(self, x: th.Tensor, member: int) -> th.Tensor:
        """One member alone: :param x: (batch, in_features)."""
        for layer, projection in zip(cast("list[StackedLinear]", self.layers), self._skips, strict=True):
            hidden = self.activation(layer.forward_member(x, member))
            if self.residual:
                hidden = hidden + (projection.forward_member(x, member) if projection is not None else x)
            x = hidden
        return x


class ResidualMlpExtractor(BaseFeaturesExtractor):
    """A residual MLP as an SB3 features extractor, for the algorithms whose networks have no residual
    option (SB3's DQN, PPO, ...): the paper's residual hidden layers ``act(W x + b) + P x`` (as
    SafeDQN's ``residual=True``), before the algorithm's own output layer.

    With ``policy_kwargs=dict(features_extractor_class=ResidualMlpExtractor,
    features_extractor_kwargs=dict(net_arch=[128, 64, 32]), net_arch=[])`` SB3's DQN is the plain
    ``[128, 64, 32]`` network with residual connections.

    :param observation_space: a flat Box space.
    :param net_arch: hidden layer sizes (at least one).
    :param activation_fn: activation after each hidden layer.
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        net_arch: list[int] | tuple[int, ...] = (64, 64),
        activation_fn: type[nn.Module] = nn.ReLU,
    ) -> None:
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"ResidualMlpExtractor takes a flat Box observation space, got {observation_space}")
        sizes = list(net_arch)
        if not sizes or any(not isinstance(size, int) or isinstance(size, bool) or size < 1 for size in sizes):
            raise ValueError(f"net_arch must be a non-empty list of positive ints, got {net_arch!r}")
        super().__init__(observation_space, features_dim=sizes[-1])
        self.mlp = StackedMLP(1, int(observation_space.shape[0]), sizes, activation_fn, residual=True)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.mlp(observations.float().unsqueeze(0)).squeeze(0)
