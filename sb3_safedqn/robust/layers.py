"""The Q-networks as the bounds see them: affine layers, monotone activations, residual skips and the heads.

:class:`NetworkLayers` reads SB3's ``QNetwork`` (an ``nn.Sequential`` MLP) and SafeDQN's
``SafeQNetwork`` (stacked members, residual layers, two dueling heads) into one description: a list
of :class:`Layer` with weights stacked over the networks' members, and the heads' output layers.
Interval bound propagation (IBP, here) and CROWN (:mod:`sb3_safedqn.robust.crown`) both work on it.
Both can also bound the network as float32 arithmetic computes it, by adding each layer's rounding
(:class:`Rounding`, per unit, from the magnitudes the bounds allow) to its bounds.
"""

from __future__ import annotations

import math
import typing
from typing import NamedTuple

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_safedqn.common.torch_layers import StackedLinear, StackedMLP

#: Activations that are monotone non-decreasing, so that an interval maps to the interval of its end points.
MONOTONE_ACTIVATIONS: tuple[type[nn.Module], ...] = (
    nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.Tanh, nn.Sigmoid, nn.ELU, nn.CELU, nn.SELU, nn.Softplus, nn.Hardtanh,
    nn.Hardsigmoid, nn.Identity,
)  # fmt: skip

#: Unit roundoff of float32 and float64.
FLOAT32_UNIT, FLOAT64_UNIT = 2.0**-24, 2.0**-53


class Interval(NamedTuple):
    """Element-wise lower and upper bounds of a tensor."""

    lower: th.Tensor
    upper: th.Tensor

    def contains(self, value: th.Tensor, tolerance: float = 0.0) -> th.Tensor:
        """Element-wise ``lower - tolerance <= value <= upper + tolerance``."""
        return (self.lower - tolerance <= value) & (value <= self.upper + tolerance)


class Box(NamedTuple):
    """An interval as centre and radius (an affine map sends it to ``W mid + b +- |W| rad`` exactly)."""

    mid: th.Tensor
    rad: th.Tensor

    @property
    def lower(self) -> th.Tensor:
        return self.mid - self.rad

    @property
    def upper(self) -> th.Tensor:
        return self.mid + self.rad

    @property
    def magnitude(self) -> th.Tensor:
        """The largest absolute value in the box, per sample: (..., d) -> (...)."""
        return (self.mid.abs() + self.rad).amax(dim=-1) if self.mid.shape[-1] else self.mid.new_zeros(self.mid.shape[:-1])

    @classmethod
    def of(cls, lower: th.Tensor, upper: th.Tensor) -> Box:
        return cls((upper + lower) / 2, (upper - lower) / 2)


class Layer(NamedTuple):
    """One hidden layer, ``h = act(h_prev @ weight + bias) [+ skip]``, with weights stacked over members.

    ``skip`` is the residual projection ``h_prev @ skip`` (members, in, out); ``identity_skip`` adds
    ``h_prev`` itself; neither: no residual.
    """

    weight: th.Tensor  # (members, in, out)
    bias: th.Tensor | None  # (members, 1, out)
    activation: nn.Module
    skip: th.Tensor | None = None
    identity_skip: bool = False


class Head(NamedTuple):
    """A head's output layer ``latent @ weight + bias`` on its member's last hidden layer.

    SafeDQN's heads give the dueling value (column 0) and the advantages; a QNetwork's gives its Q-values.
    """

    weight: th.Tensor  # (h, outputs)
    bias: th.Tensor  # (outputs,)
    member: int
    dueling: bool


def check_activation(activation: nn.Module, where: str) -> None:
    """A ValueError unless ``activation`` is one the bounds cover (monotone non-decreasing, with a bounded slope)."""
    if not isinstance(activation, MONOTONE_ACTIVATIONS):
        names = ", ".join(cls.__name__ for cls in MONOTONE_ACTIVATIONS)
        raise ValueError(
            f"interval bounds need a monotone non-decreasing activation; {where} uses {type(activation).__name__} "
            f"(supported: {names})"
        )
    if isinstance(activation, nn.LeakyReLU) and activation.negative_slope < 0:
        raise ValueError(
            f"interval bounds need a monotone non-decreasing activation; {where} uses LeakyReLU with negative_slope "
            f"{activation.negative_slope} < 0, which decreases below 0"
        )
    if isinstance(activation, nn.ELU) and activation.alpha < 0:
        raise ValueError(
            f"interval bounds need a monotone non-decreasing activation; {where} uses ELU with alpha {activation.alpha} "
            "< 0, which decreases below 0 (alpha * (exp(x) - 1) falls as x rises); use alpha >= 0"
        )
    if isinstance(activation, nn.CELU) and activation.alpha < 0:
        raise ValueError(
            f"{where} uses CELU with alpha {activation.alpha} < 0: its slope exp(x / alpha) grows without bound below 0, "
            "so no bound on float32 rounding holds for it (and it is not the CELU of the literature); use alpha > 0"
        )


def activation_rounding(activation: nn.Module) -> tuple[float, float]:
    """(k, c): evaluating the activation in floating point adds at most ``k * unit * (|output| + c)``.

    Clamps and ReLU are exact; a multiplication rounds once; the transcendental ones (exp, expm1,
    log1p, tanh) are taken to be accurate to a few ulp, as libm's and PyTorch's vectorised versions
    are, with a margin. Hardsigmoid's ``x / 6 + 1 / 2`` can cancel, so its error is absolute.
    """
    if isinstance(activation, (nn.ReLU, nn.ReLU6, nn.Hardtanh, nn.Identity)):
        return 0.0, 0.0
    if isinstance(activation, nn.LeakyReLU):
        return 1.0, 0.0
    if isinstance(activation, nn.Hardsigmoid):
        return 3.0, 1.0
    return 16.0, 0.0


def gamma(k: float, unit: float) -> float:
    """Higham's gamma_k = k u / (1 - k u): the relative error bound of a sum or dot product of k terms."""
    return k * unit / (1.0 - k * unit)


def check_covered(q_net: nn.Module) -> None:
    """A ValueError unless the bounds cover the network's features extractor and observation space."""
    observation_space = q_net.observation_space
    if not isinstance(observation_space, spaces.Box) or is_image_space(observation_space):
        raise ValueError(
            f"interval bounds are implemented for MLP policies on (non-image) Box observations, got {observation_space}"
        )
    if type(q_net.features_extractor) is not FlattenExtractor or getattr(q_net, "safety_features_extractor", None):
        raise ValueError(
            "interval bounds are implemented for MLP policies (FlattenExtractor), got the features extractor "
            f"{type(q_net.features_extractor).__name__}"
        )


class NetworkLayers(NamedTuple):
    """A Q-network as layers over stacked members, and its heads (by name: ``"q"``, or ``"goal"`` and ``"safety"``)."""

    layers: list[Layer]
    heads: dict[str, Head]
    n_members: int
    n_inputs: int


def read_sequential(modules: list[nn.Module], where: str) -> tuple[list[Layer], nn.Linear]:
    """The hidden layers and the output layer of an MLP ``nn.Sequential`` (SB3's ``create_mlp``), one member."""
    if not modules or not isinstance(modules[-1], nn.Linear):
        raise ValueError(f"interval bounds expect {where} to be an MLP ending in nn.Linear, got {modules}")
    layers: list[Layer] = []
    index = 0
    while index < len(modules) - 1:
        linear = modules[index]
        if not isinstance(linear, nn.Linear):
            raise ValueError(f"interval bounds expect {where} to alternate nn.Linear and activations, got {modules}")
        activation = modules[index + 1] if index + 1 < len(modules) - 1 else nn.Identity()
        if isinstance(activation, nn.Linear):  # two affine layers in a row: an identity between them
            activation, index = nn.Identity(), index + 1
        else:
            check_activation(activation, where)
            index += 2
        bias = None if linear.bias is None else linear.bias.view(1, 1, -1)
        layers.append(Layer(linear.weight.T.unsqueeze(0), bias, activation))
    return layers, modules[-1]


def read_network(q_net: nn.Module) -> NetworkLayers:
    """The description of a ``QNetwork`` or ``SafeQNetwork`` (live views of its parameters)."""
    n_inputs = int(math.prod(typing.cast("tuple[int, ...]", q_net.observation_space.shape)))  # a Box (check_covered)
    if hasattr(q_net, "stacked_q_values"):  # SafeDQN's SafeQNetwork
        trunk, stacked_heads = typing.cast(StackedMLP, q_net.trunk), typing.cast(StackedLinear, q_net.heads)
        n_trunks = typing.cast(int, q_net.n_trunks)
        check_activation(trunk.activation, "the SafeDQN trunk")
        layers = []
        for layer, projection in zip(typing.cast("list[StackedLinear]", trunk.layers), trunk._skips, strict=True):
            skip = projection.weight if trunk.residual and projection is not None else None
            layers.append(Layer(layer.weight, layer.bias, trunk.activation, skip, trunk.residual and projection is None))
        shared = n_trunks == 1
        head_bias = stacked_heads.bias
        assert head_bias is not None  # SafeQNetwork's heads have biases
        heads = {
            name: Head(stacked_heads.weight[index], head_bias[index, 0], 0 if shared else index, True)
            for name, index in (("goal", 0), ("safety", 1))  # the GOAL and SAFETY member indices of the policy
        }
        return NetworkLayers(layers, heads, n_trunks, n_inputs)
    if type(getattr(q_net, "q_net", None)).__name__ == "DuelingHead":
        raise ValueError("interval bounds do not cover DuelingDQNPolicy's dueling head; they cover SafeDQN's "
                         "dueling heads and SB3's plain QNetwork")  # fmt: skip
    layers, last = read_sequential(list(getattr(q_net, "q_net", [])), "the Q-network")
    bias = last.bias if last.bias is not None else th.zeros(last.out_features, device=last.weight.device)
    return NetworkLayers(layers, {"q": Head(last.weight.T, bias, 0, False)}, 1, n_inputs)


def cast(network: NetworkLayers, dtype: th.dtype) -> NetworkLayers:
    """The description with every tensor in ``dtype`` (the same object when it already is)."""
    if network.heads[next(iter(network.heads))].weight.dtype == dtype:
        return network

    def to(tensor: th.Tensor | None) -> th.Tensor | None:
        return None if tensor is None else tensor.to(dtype)

    layers = [Layer(to(l.weight), to(l.bias), l.activation, to(l.skip), l.identity_skip) for l in network.layers]  # type: ignore[arg-type]  # noqa: E741
    heads = {name: Head(to(h.weight), to(h.bias), h.member, h.dueling) for name, h in network.heads.items()}  # type: ignore[arg-type]
    return NetworkLayers(layers, heads, network.n_members, network.n_inputs)


# ----------------------------------------------------------------------------- interval bound propagation
def affine(box: Box, weight: th.Tensor, bias: th.Tensor | None) -> Box:
    """``box @ weight + bias`` exactly: box (..., in), weight (in, out) or stacked (members, in, out)."""
    if weight.dim() == 3:
        mid = th.bmm(box.mid, weight) if bias is None else th.baddbmm(bias, box.mid, weight)
        return Box(mid, th.bmm(box.rad, weight.abs()))
    mid = box.mid @ weight if bias is None else box.mid @ weight + bias
    return Box(mid, box.rad @ weight.abs())


def activate(activation: nn.Module, box: Box) -> Box:
    """A monotone activation's image of the box: the interval of its end points."""
    function = th.relu if type(activation) is nn.ReLU else activation  # th.relu: ReLU's function without the module call
    lower, upper = function(box.mid - box.rad), function(box.mid + box.rad)
    return Box((upper + lower) / 2, (upper - lower) / 2)


class Rounding(NamedTuple):
    """Per-unit bounds of what floating-point rounding adds in one layer (same shape as its boxes).

    ``pre``: |fl(z) - z| for the pre-activation z = h W + b of a float input h, at most
    gamma_{n+1} (|h| |W| + |b|) (Higham, "Accuracy and Stability of Numerical Algorithms", ch. 3: a
    dot product of n terms plus a bias, in any summation order). ``post``: what the activation's own
    evaluation, a residual skip's product and the addition add to the layer's output.
    """

    pre: th.Tensor
    post: th.Tensor | None  # None: nothing (an exact activation such as ReLU, and no skip)


def _member_weights(layer: Layer, member: int | None) -> tuple[th.Tensor, th.Tensor | None, th.Tensor | None]:
    if member is None:
        return layer.weight, layer.bias, layer.skip
    return layer.weight[member], None if layer.bias is None else layer.bias[member, 0], (
        None if layer.skip is None else layer.skip[member])  # fmt: skip


def _abs_product(magnitude: th.Tensor, weight: th.Tensor) -> th.Tensor:
    return th.bmm(magnitude, weight.abs()) if weight.dim() == 3 else magnitude @ weight.abs()


def pre_rounding(layer: Layer, box: Box, unit: float, member: int | None = None) -> th.Tensor:
    """:class:`Rounding`'s ``pre`` of a layer at float inputs in ``box``: gamma_{n+1} (|h| |W| + |b|)."""
    weight, bias, _ = _member_weights(layer, member)
    product = _abs_product(box.mid.abs() + box.rad, weight)
    return gamma(weight.shape[-2] + 1, unit) * (product if bias is None else product + bias.abs())


def post_rounding(layer: Layer, box: Box, pre: Box, out: Box, unit: float, member: int | None = None
                  ) -> th.Tensor | None:  # fmt: skip
    """:class:`Rounding`'s ``post``: the activation's evaluation on ``pre``, and a skip's product and addition (``out``:
    the layer's output box before this rounding); None when there is none."""
    weight, _, skip = _member_weights(layer, member)
    k, constant = activation_rounding(layer.activation)
    post = None
    if k:
        activated = activate(layer.activation, pre)
        post = k * unit * (activated.mid.abs() + activated.rad + constant)
    if skip is not None:
        projected = gamma(weight.shape[-2], unit) * _abs_product(box.mid.abs() + box.rad, skip)
        post = projected if post is None else post + projected
    if skip is not None or layer.identity_skip:
        addition = unit * (out.mid.abs() + out.rad)
        post = addition if post is None else post + addition
    return post


def hidden(layer: Layer, box: Box, pre: Box | None = None, member: int | None = None, unit: float | None = None
           ) -> tuple[Box, Box, Rounding | None]:  # fmt: skip
    """(pre-activation box, output box, rounding) of one layer, for every member (box (members, batch, in)) or one.

    :param pre: a (tighter) pre-activation box to use instead of IBP's (including its rounding already).
    :param member: compute this member alone (box (batch, in)).
    :param unit: the unit roundoff of the network's arithmetic: the boxes then also contain the values
        that arithmetic computes at float inputs in ``box`` (each layer's :class:`Rounding` added);
        None: the exact network's values only.
    """
    weight, bias, skip = _member_weights(layer, member)
    rounding_pre = None if unit is None else pre_rounding(layer, box, unit, member)
    if pre is None:
        pre = affine(box, weight, bias)
        if rounding_pre is not None:
            pre = Box(pre.mid, pre.rad + rounding_pre)
    out = activate(layer.activation, pre)
    if skip is not None:
        projected = affine(box, skip, None)
        out = Box(out.mid + projected.mid, out.rad + projected.rad)
    elif layer.identity_skip:
        out = Box(out.mid + box.mid, out.rad + box.rad)
    if unit is None or rounding_pre is None:
        return pre, out, None
    post = post_rounding(layer, box, pre, out, unit, member)
    return pre, out if post is None else Box(out.mid, out.rad + post), Rounding(rounding_pre, post)


# ----------------------------------------------------------------------------- rounding in the heads
class HeadConstants(NamedTuple):
    """What a head's rounding bound needs from its output layer: its shape and |W|, |b| (float64)."""

    fan_in: int
    outputs: int
    abs_weight: th.Tensor  # (h, outputs)
    abs_bias: th.Tensor  # (outputs,)
    dueling: bool


def head_constants(head: Head) -> HeadConstants:
    fan_in, outputs = head.weight.shape
    return HeadConstants(fan_in, outputs, head.weight.detach().double().abs(), head.bias.detach().double().abs(),
                         head.dueling)  # fmt: skip


def output_magnitude(head: HeadConstants, latent_magnitude: th.Tensor) -> float:
    """The largest ``sum_i |W_ik| |h_i| + |b_k|`` over outputs k and batch, for |h| <= ``latent_magnitude`` (batch, h)."""
    if not head.outputs:
        return 0.0
    return float((latent_magnitude.detach().double() @ head.abs_weight + head.abs_bias).amax())


def head_error(head: HeadConstants, magnitude: float, unit: float = FLOAT32_UNIT) -> tuple[float, float]:
    """(error bound, magnitude bound) of a head's float Q-values at a float last hidden layer, against the exact
    Q-values of that same hidden layer; ``magnitude`` is :func:`output_magnitude` there.

    The output layer rounds by at most gamma_{h+1} (|W| |h| + |b|); a dueling head's Q = V + A_a -
    agg_b A_b adds the errors of V, A_a and the baseline (a mean of n values rounds once more) and
    two roundings of magnitude at most 3 max|output|. The hidden layers' rounding is not here: the
    rounding-aware bounds (``rounding=True``) contain the float hidden layers already.
    """
    error = gamma(head.fan_in + 1, unit) * magnitude
    if not head.dueling:
        return error, magnitude
    return 3 * error + gamma(head.outputs + 6, unit) * magnitude, 3 * magnitude


def magnitude_product(network: NetworkLayers) -> float:
    """A bound on the magnitude of every intermediate product in an IBP or CROWN pass, relative to the inputs.

    The product over the layers of (1 + the larger of the largest row and column sums of |W|, and
    of |P|), times the head's; multiplied by the inputs' and biases' magnitudes it bounds every
    centre, radius, relaxation-weighted coefficient and partial sum those passes form, so that
    gamma_k times it bounds their float64 rounding.
    """
    product = 1.0
    matrices = [layer.weight for layer in network.layers] + [head.weight.unsqueeze(0) for head in network.heads.values()]
    skips = [layer.skip for layer in network.layers if layer.skip is not None]
    for weight in matrices + skips:
        absolute = weight.detach().double().abs()
        if absolute.numel():
            product *= 1.0 + max(float(absolute.sum(dim=1).amax()), float(absolute.sum(dim=2).amax()))
    return 2.0 * product


def bias_magnitude(network: NetworkLayers) -> float:
    """The sum over layers and heads of the largest |bias|."""
    total = 0.0
    for layer in network.layers:
        if layer.bias is not None and layer.bias.numel():
            total += float(layer.bias.detach().abs().amax())
    for head in network.heads.values():
        if head.bias.numel():
            total += float(head.bias.detach().abs().amax())
    return total
