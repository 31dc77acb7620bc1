"""A features extractor that attends over a variable set of neighbours, padded and masked.

A k-nearest observation truncates the traffic: the (k+1)-th aircraft is invisible however close it
comes. Brittain and Wei's D2MAV-A instead encodes every neighbour with one shared network and pools
the encodings with attention weights computed from the ownship's state, so that the policy sees any
number of neighbours and no order among them. :class:`NeighbourAttentionExtractor` does that for SB3
policies (DQN, SafeDQN, PPO alike), on a flat ``Box`` observation laid out as

    [neighbour 1 features, ..., neighbour n features, mask of the n neighbours, own features]

where the mask is 1 for a neighbour that is present and 0 for a padding slot. Padding slots get no
attention weight whatever their features say, and an observation with no neighbour at all pools to
zeros. The mask is read as ``mask > 0.5``, so an l-inf perturbation below 0.5 (every attack in this
library's studies) cannot make a padding slot appear or a neighbour vanish; the gradient flows
through the neighbour and own features, so the attacks work as on an MLP. Interval and CROWN bounds
(:mod:`sb3_safedqn.robust`) cover MLP extractors only and refuse this one with a clear error.
"""

from __future__ import annotations

import math

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_safedqn._checks import check_integer


class NeighbourAttentionExtractor(BaseFeaturesExtractor):
    """Multi-head attention of the ownship over its neighbours, concatenated with the ownship's own encoding.

    Each neighbour's features are encoded by one shared MLP into ``embed_dim`` values; the ownship's
    features by another. Each of ``n_heads`` heads scores every present neighbour by the scaled dot
    product of a query from the ownship's encoding and a key from the neighbour's, and pools the
    neighbours' values by the softmax of the scores over the present ones. The features are the
    ownship's encoding followed by the pooled values: ``2 * embed_dim`` numbers.

    :param observation_space: a flat ``Box`` of ``n_neighbours * neighbour_dim + n_neighbours + own_dim`` values.
    :param n_neighbours: the neighbour slots (padded).
    :param neighbour_dim: features per neighbour.
    :param embed_dim: width of every encoding; a multiple of ``n_heads``.
    :param n_heads: attention heads.
    """

    def __init__(
        self, observation_space: spaces.Box, n_neighbours: int, neighbour_dim: int, embed_dim: int = 64, n_heads: int = 4
    ) -> None:
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"NeighbourAttentionExtractor needs a flat Box observation space, got {observation_space}")
        self.n_neighbours = check_integer(n_neighbours, "n_neighbours", minimum=1)
        self.neighbour_dim = check_integer(neighbour_dim, "neighbour_dim", minimum=1)
        self.n_heads = check_integer(n_heads, "n_heads", minimum=1)
        embed_dim = check_integer(embed_dim, "embed_dim", minimum=1)
        if embed_dim % self.n_heads:
            raise ValueError(f"embed_dim must be a multiple of n_heads ({self.n_heads}), got {embed_dim}")
        size = observation_space.shape[0]
        self.own_dim = size - self.n_neighbours * (self.neighbour_dim + 1)
        if self.own_dim < 1:
            raise ValueError(
                f"an observation of {size} values cannot hold {self.n_neighbours} neighbours of {self.neighbour_dim} "
                f"features, their mask ({self.n_neighbours}) and at least one own feature"
            )
        super().__init__(observation_space, 2 * embed_dim)
        self.embed_dim = embed_dim
        self.neighbour_encoder = _encoder(self.neighbour_dim, embed_dim)
        self.own_encoder = _encoder(self.own_dim, embed_dim)
        self.query = nn.Linear(embed_dim, embed_dim)
        self.key = nn.Linear(embed_dim, embed_dim)
        self.value = nn.Linear(embed_dim, embed_dim)

    def split(self, observations: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """(neighbours (batch, n, neighbour_dim), present (batch, n) bool, own (batch, own_dim)) of a batch."""
        n, d = self.n_neighbours, self.neighbour_dim
        neighbours = observations[:, : n * d].reshape(-1, n, d)
        present = observations[:, n * d : n * d + n] > 0.5
        return neighbours, present, observations[:, n * d + n :]

    def attention(self, observations: th.Tensor) -> th.Tensor:
        """The attention weights (batch, n_heads, n_neighbours): 0 on padding slots, summing to 1 over the
        present neighbours (all 0 when there is none)."""
        return self._attend(observations)[1]

    def _attend(self, observations: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        neighbours, present, own = self.split(observations)
        batch, n, heads, width = observations.shape[0], self.n_neighbours, self.n_heads, self.embed_dim // self.n_heads
        encoded, own_encoded = self.neighbour_encoder(neighbours), self.own_encoder(own)
        query = self.query(own_encoded).view(batch, heads, 1, width)
        keys = self.key(encoded).view(batch, n, heads, width).transpose(1, 2)  # (batch, heads, n, width)
        values = self.value(encoded).view(batch, n, heads, width).transpose(1, 2)
        scores = (query @ keys.transpose(-1, -2)).squeeze(2) / math.sqrt(width)  # (batch, heads, n)
        mask = present[:, None, :]
        # A finite fill, then the mask again: -inf would make a row with no neighbour a softmax over nothing,
        # NaN, and its NaN would reach the gradients through any where(); this row's weights are all 0.
        weights = th.softmax(scores.masked_fill(~mask, -1e9), dim=-1) * mask
        pooled = (weights.unsqueeze(-1) * values).sum(dim=2).reshape(batch, self.embed_dim)
        return own_encoded, weights, pooled

    def forward(self, observations: th.Tensor) -> th.Tensor:
        own_encoded, _, pooled = self._attend(observations)
        return th.cat([own_encoded, pooled], dim=1)


def _encoder(inputs: int, width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
