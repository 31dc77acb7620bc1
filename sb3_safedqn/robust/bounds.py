"""Interval bound propagation (IBP) through the Q-networks of SB3's DQN and of SafeDQN.

``auto-lirpa`` would do this for any graph, but its releases pin old torch versions (0.3, the one
on PyPI, needs torch < 1.13), so it cannot be installed beside this package's torch. The networks
here are small and few: MLPs of affine layers and monotone activations, SafeDQN's stacked members,
its residual layers ``act(W x + b) + P x``, and the dueling heads. Their interval arithmetic is
written out below (see docs/robustness.md).

Intervals are kept as a centre and a radius: an affine layer maps them exactly,
``W mid + b +- |W| rad``, and a monotone activation maps the end points. The last layer is not
bounded on its own: every quantity the decision depends on (a difference of two actions' Q-values,
an action's Q-value minus the head's mean) is an affine function of the last hidden layer, and is
bounded as one (the "elision of the last layer" of Gowal et al., 2018), which is much tighter than
subtracting two intervals.
"""

from __future__ import annotations

from typing import NamedTuple

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_safedqn.common.dueling import DuelingHead

#: Activations that are monotone non-decreasing, so that an interval maps to the interval of its end points.
MONOTONE_ACTIVATIONS: tuple[type[nn.Module], ...] = (
    nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.Tanh, nn.Sigmoid, nn.ELU, nn.CELU, nn.SELU, nn.Softplus, nn.Hardtanh,
    nn.Hardsigmoid, nn.Identity,
)  # fmt: skip


class Interval(NamedTuple):
    """Element-wise lower and upper bounds of a tensor."""

    lower: th.Tensor
    upper: th.Tensor

    def contains(self, value: th.Tensor, tolerance: float = 0.0) -> th.Tensor:
        """Element-wise ``lower - tolerance <= value <= upper + tolerance``."""
        return (self.lower - tolerance <= value) & (value <= self.upper + tolerance)


class _Box(NamedTuple):
    """An interval as centre and radius."""

    mid: th.Tensor
    rad: th.Tensor


def _check_activation(activation: nn.Module, where: str) -> None:
    if not isinstance(activation, MONOTONE_ACTIVATIONS) or (
        isinstance(activation, nn.LeakyReLU) and activation.negative_slope < 0
    ):
        names = ", ".join(cls.__name__ for cls in MONOTONE_ACTIVATIONS)
        raise ValueError(
            f"interval bounds need a monotone non-decreasing activation; {where} uses {type(activation).__name__} "
            f"(supported: {names})"
        )


def _check_features(q_net: nn.Module, observation_space: spaces.Space) -> None:
    if not isinstance(observation_space, spaces.Box) or is_image_space(observation_space):
        raise ValueError(
            f"interval bounds are implemented for MLP policies on (non-image) Box observations, got {observation_space}"
        )
    if type(q_net.features_extractor) is not FlattenExtractor or getattr(q_net, "safety_features_extractor", None):
        raise ValueError(
            "interval bounds are implemented for MLP policies (FlattenExtractor), got the features extractor "
            f"{type(q_net.features_extractor).__name__}"
        )


def _activate(activation: nn.Module, box: _Box) -> _Box:
    lower, upper = activation(box.mid - box.rad), activation(box.mid + box.rad)
    return _Box((upper + lower) / 2, (upper - lower) / 2)


def _stacked(box: _Box, weight: th.Tensor, bias: th.Tensor | None) -> _Box:
    """An affine layer of stacked members: ``weight`` (members, in, out), box (members, batch, in)."""
    mid = th.bmm(box.mid, weight) if bias is None else th.baddbmm(bias, box.mid, weight)
    return _Box(mid, th.bmm(box.rad, weight.abs()))


def _functional(box: _Box, weight: th.Tensor, bias: th.Tensor) -> Interval:
    """Bounds of ``z @ weight + bias`` over the box of z: box (batch, h), weight (h, k), bias (k)."""
    mid = box.mid @ weight + bias
    rad = box.rad @ weight.abs()
    return Interval(mid - rad, mid + rad)


class PairBounds(NamedTuple):
    """Bounds of what a decision depends on, over a box of observations (n = number of actions).

    ``total[i, b, a]`` bounds Q_total(b) - Q_total(a). For a SafeDQN, ``safety[i, a, j]`` bounds
    Q_safety(a) - Q_safety(j), ``safety_vs_mean[i, a]`` bounds Q_safety(a) - mean_j Q_safety(j)
    and ``safety_value[i, a]`` bounds Q_safety(a) itself; they are None for a DQN.
    """

    total: Interval
    safety: Interval | None = None
    safety_vs_mean: Interval | None = None
    safety_value: Interval | None = None


class NetworkBounds:
    """Interval bounds of a DQN ``QNetwork`` or a SafeDQN ``SafeQNetwork`` over boxes of observations.

    :param q_net: the network (``model.q_net``).
    :raises ValueError: for a network or layer these bounds do not cover (a CNN, a Dict observation,
        a non-monotone activation such as GELU or SiLU).
    """

    def __init__(self, q_net: nn.Module) -> None:
        from sb3_safedqn.safedqn.policies import SafeQNetwork  # here: the SafeDQN package imports this one

        _check_features(q_net, q_net.observation_space)
        self.q_net = q_net
        self.multi_head = isinstance(q_net, SafeQNetwork)
        if self.multi_head:
            _check_activation(q_net.trunk.activation, "the SafeDQN trunk")
            self.n_actions = int(q_net.action_space.n)
        else:
            if isinstance(getattr(q_net, "q_net", None), DuelingHead):
                raise ValueError("interval bounds do not cover DuelingDQNPolicy's dueling head; they cover SafeDQN's "
                                 "dueling heads and SB3's plain QNetwork")  # fmt: skip
            layers = list(getattr(q_net, "q_net", []))
            if not layers or not isinstance(layers[-1], nn.Linear):
                raise ValueError(f"interval bounds expect a QNetwork whose q_net is an MLP ending in nn.Linear, got {q_net}")
            for layer in layers[:-1]:
                if not isinstance(layer, nn.Linear):
                    _check_activation(layer, "the Q-network")
            self.n_actions = layers[-1].out_features

    # ------------------------------------------------------------------ the hidden layers
    def _latent(self, low: th.Tensor, high: th.Tensor, dtype: th.dtype) -> _Box:
        """The last hidden layer's box: (members, batch, h) for a SafeQNetwork, (1, batch, h) for a QNetwork."""
        low, high = low.flatten(1).to(dtype), high.flatten(1).to(dtype)
        box = _Box((high + low) / 2, (high - low) / 2)
        if self.multi_head:
            trunk = self.q_net.trunk
            box = _Box(box.mid.expand(trunk.layers[0].n_members, -1, -1), box.rad.expand(trunk.layers[0].n_members, -1, -1))
            for layer, projection in zip(trunk.layers, trunk._skips, strict=True):
                hidden = _activate(trunk.activation, _stacked(box, layer.weight.to(dtype), layer.bias.to(dtype)))
                if trunk.residual:  # act(Wx + b) + Px: the two terms bounded separately, then added
                    skip = _stacked(box, projection.weight.to(dtype), None) if projection is not None else box
                    hidden = _Box(hidden.mid + skip.mid, hidden.rad + skip.rad)
                box = hidden
            return box
        for layer in list(self.q_net.q_net)[:-1]:
            if isinstance(layer, nn.Linear):
                weight = layer.weight.to(dtype)
                mid = box.mid @ weight.T + (layer.bias.to(dtype) if layer.bias is not None else 0)
                box = _Box(mid, box.rad @ weight.T.abs())
            else:
                box = _activate(layer, box)
        return _Box(box.mid.unsqueeze(0), box.rad.unsqueeze(0))

    # ------------------------------------------------------------------ the heads
    def _advantage_weights(self, head: int, dtype: th.dtype) -> tuple[th.Tensor, th.Tensor]:
        """(h, n) weights and (n,) biases of a head's advantages (a QNetwork: its Q-values)."""
        if self.multi_head:
            heads = self.q_net.heads
            return heads.weight[head, :, 1:].to(dtype), heads.bias[head, 0, 1:].to(dtype)
        last = list(self.q_net.q_net)[-1]
        bias = last.bias if last.bias is not None else th.zeros(last.out_features)
        return last.weight.T.to(dtype), bias.to(dtype)

    @staticmethod
    def _pairs(weight: th.Tensor, bias: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Weights (h, n*n) and biases (n*n) of every difference ``f_a - f_j`` (row-major in a, j)."""
        h, n = weight.shape
        return (weight.unsqueeze(2) - weight.unsqueeze(1)).reshape(h, n * n), (bias.unsqueeze(1) - bias.unsqueeze(0)).reshape(
            -1
        )

    def pair_bounds(self, low: th.Tensor, high: th.Tensor, dtype: th.dtype = th.float32) -> PairBounds:
        """Bounds over the boxes ``[low, high]`` (batch, *obs_shape), differentiable in the network's weights.

        Every difference of two actions' values of one head is an affine function of its trunk's
        last hidden layer, whatever the dueling aggregation (the baseline cancels), and the total's
        differences add the two heads' (one affine function of the shared trunk when there is one).
        """
        latent = self._latent(low, high, dtype)
        n, batch = self.n_actions, latent.mid.shape[1]

        def member(index: int) -> _Box:
            return _Box(latent.mid[index], latent.rad[index])

        if not self.multi_head:
            total = _functional(member(0), *self._pairs(*self._advantage_weights(0, dtype)))
            return PairBounds(Interval(total.lower.view(batch, n, n), total.upper.view(batch, n, n)))
        from sb3_safedqn.safedqn.policies import GOAL, SAFETY

        goal_w, goal_b = self._pairs(*self._advantage_weights(GOAL, dtype))
        safety_w, safety_b = self._pairs(*self._advantage_weights(SAFETY, dtype))
        safety_trunk = member(SAFETY if self.q_net.n_trunks == 2 else 0)
        safety = _functional(safety_trunk, safety_w, safety_b)
        if self.q_net.n_trunks == 1:  # one trunk: the sum is one affine function of it
            total = _functional(member(0), goal_w + safety_w, goal_b + safety_b)
        else:
            goal = _functional(member(GOAL), goal_w, goal_b)
            total = Interval(goal.lower + safety.lower, goal.upper + safety.upper)
        weight, bias = self._advantage_weights(SAFETY, dtype)
        vs_mean = _functional(safety_trunk, weight - weight.mean(dim=1, keepdim=True), bias - bias.mean())
        value = self._head_values(safety_trunk, SAFETY, dtype)

        def square(interval: Interval) -> Interval:
            return Interval(interval.lower.view(batch, n, n), interval.upper.view(batch, n, n))

        return PairBounds(square(total), square(safety), vs_mean, value)

    def _head_values(self, box: _Box, head: int, dtype: th.dtype) -> Interval:
        """Bounds of a dueling head's Q-values, (batch, n)."""
        heads = self.q_net.heads
        value_w, value_b = heads.weight[head, :, :1].to(dtype), heads.bias[head, 0, :1].to(dtype)
        weight, bias = self._advantage_weights(head, dtype)
        if self.q_net.dueling_aggregation == "mean":
            return _functional(box, value_w + weight - weight.mean(dim=1, keepdim=True), value_b + bias - bias.mean())
        # V + A_a - max_j A_j = min_j (V + A_a - A_j): each term is affine, and the min of bounds bounds the min.
        pair_w, pair_b = self._pairs(weight, bias)
        terms = _functional(box, value_w + pair_w, value_b + pair_b)
        batch, n = box.mid.shape[0], self.n_actions
        return Interval(terms.lower.view(batch, n, n).amin(dim=2), terms.upper.view(batch, n, n).amin(dim=2))

    def q_bounds(self, low: th.Tensor, high: th.Tensor, dtype: th.dtype = th.float32) -> dict[str, Interval]:
        """Bounds of each head's Q-values over the boxes: ``"total"``, and ``"goal"`` and ``"safety"`` for a SafeDQN."""
        latent = self._latent(low, high, dtype)
        if not self.multi_head:
            return {"total": _functional(_Box(latent.mid[0], latent.rad[0]), *self._advantage_weights(0, dtype))}
        from sb3_safedqn.safedqn.policies import GOAL, SAFETY

        bounds = {}
        for name, head in (("goal", GOAL), ("safety", SAFETY)):
            index = head if self.q_net.n_trunks == 2 else 0
            bounds[name] = self._head_values(_Box(latent.mid[index], latent.rad[index]), head, dtype)
        bounds["total"] = Interval(
            bounds["goal"].lower + bounds["safety"].lower, bounds["goal"].upper + bounds["safety"].upper
        )
        return bounds


def observation_box(observations: th.Tensor, epsilon: float, low: th.Tensor, high: th.Tensor, widen: float = 0.0) -> Interval:
    """The l-inf ball of radius ``epsilon`` around each observation, clipped to the bounds ``[low, high]``.

    Both ends are clipped into the bounds, as the attacks clip (so an observation outside the bounds
    gives the box of the points an attack can reach from it).

    :param widen: extra relative radius that covers the float32 rounding of ``x +- epsilon``.
    """
    slack = epsilon + widen * (1 + observations.abs()) if widen else epsilon
    lower = th.minimum(th.maximum(observations - slack, low), high)
    upper = th.maximum(th.minimum(observations + slack, high), low)
    return Interval(lower, upper)
