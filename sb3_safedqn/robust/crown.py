"""CROWN: backward linear-relaxation bounds (Zhang et al., NeurIPS 2018) through the networks of :mod:`.layers`.

Each activation is enclosed, over its pre-activation interval [l, u], between two lines,
``alpha_L z + beta_L <= act(z) <= alpha_U z + beta_U``. A linear function of the last hidden layer
(a difference of two actions' values, say) is then pushed back layer by layer: through an
activation by taking, coefficient by coefficient, the lower line where the coefficient is positive
and the upper one where it is negative, through an affine layer (and a residual skip) exactly. At
the input it is a linear function of the observation, whose minimum over the box is exact. That
is a sound lower bound of the function over the box; an upper bound is the lower bound of its negation.

The relaxations need the pre-activation bounds of every layer. CROWN proper computes them the same
way, layer by layer (``full=True``); CROWN-IBP (Zhang et al., ICLR 2020) takes IBP's instead and
runs the backward pass for the final quantities only. Either way the pre-activation bounds used
are the intersection of the backward ones with IBP's, both sound, so the relaxations are never
looser than IBP's intervals allow.

Relaxations, by the activation's shape:

* ReLU and LeakyReLU (0 <= slope <= 1, convex): the chord above; below, the line through the
  origin of slope 1 or the negative slope, whichever is closer (CROWN's adaptive choice);
  LeakyReLU with a slope above 1 is concave, and the roles swap;
* Identity: itself;
* convex smooth ones (ELU with alpha <= 1, CELU, Softplus with beta > 0): the chord above, the
  tangent at the midpoint below;
* Tanh and Sigmoid: convex below 0 and concave above it: on an interval on one side, chord and
  tangent as for a convex (concave) function; across 0, the constant bounds act(l) and act(u);
* every other covered activation (SELU, ELU with alpha > 1, Hardtanh, ReLU6, Hardsigmoid): exact
  on an interval within one linear piece, else the constant bounds act(l) and act(u) (with which
  the backward pass is IBP at that layer).
"""

from __future__ import annotations

from typing import NamedTuple, cast

import torch as th
from torch import nn

from sb3_safedqn.robust.layers import Box, Layer, NetworkLayers, Rounding, activate, affine, post_rounding, pre_rounding

#: The bound methods: interval bound propagation, CROWN, and CROWN-IBP (IBP's intermediate bounds, CROWN's last pass).
BOUND_METHODS = ("ibp", "crown", "crown-ibp")


class Relaxation(NamedTuple):
    """``lower_slope * z + lower_intercept <= act(z) <= upper_slope * z + upper_intercept`` on a layer's box, (batch, h).

    An intercept of None is 0 (ReLU's lower line, say), which the backward pass then skips.
    """

    lower_slope: th.Tensor
    lower_intercept: th.Tensor | None
    upper_slope: th.Tensor
    upper_intercept: th.Tensor | None


def _relu_relaxation(lower: th.Tensor, upper: th.Tensor, negative_slope: float = 0.0) -> Relaxation:
    """CROWN's ReLU (LeakyReLU, with 0 <= slope < 1) relaxation in closed form: the chord above, the adaptive line
    through the origin below. With u+ = max(u, 0) and l- = min(l, 0): the chord's slope is s + (1 - s) u+ / (u+ - l-)
    (exact on a stable interval, where u+ = 0 or l- = 0), its intercept -(slope - s) l-."""
    positive, negative = upper.clamp(min=0), lower.clamp(max=0)
    share = positive / (positive - negative).clamp(min=th.finfo(lower.dtype).tiny)
    upper_slope = negative_slope + (1 - negative_slope) * share
    upper_intercept = -(1 - negative_slope) * share * negative
    lower_slope = (positive + negative >= 0).to(lower.dtype)  # 1 where u >= -l, else the negative slope
    if negative_slope:
        lower_slope = negative_slope + (1 - negative_slope) * lower_slope
    return Relaxation(lower_slope, None, upper_slope, upper_intercept)


def check_method(method: str) -> str:
    """``method`` if it is one of :data:`BOUND_METHODS`; anything else is a ValueError."""
    if method not in BOUND_METHODS:
        raise ValueError(f"method must be one of {BOUND_METHODS}, got {method!r}")
    return method


def _slope(activation: nn.Module, z: th.Tensor) -> th.Tensor:
    """The derivative of a smooth covered activation at z (for tangents)."""
    if isinstance(activation, nn.ELU):
        return th.where(z > 0, th.ones_like(z), activation.alpha * th.exp(th.clamp(z, max=0.0)))
    if isinstance(activation, nn.CELU):
        return th.where(z > 0, th.ones_like(z), th.exp(th.clamp(z, max=0.0) / activation.alpha))
    if isinstance(activation, nn.Softplus):
        scaled = activation.beta * z
        return th.where(scaled > activation.threshold, th.ones_like(z), th.sigmoid(scaled))
    if isinstance(activation, nn.Tanh):
        return 1 - th.tanh(z) ** 2
    if isinstance(activation, nn.Sigmoid):
        s = th.sigmoid(z)
        return s * (1 - s)
    raise TypeError(f"no tangent for {activation}")


def _convexity(activation: nn.Module) -> str:
    """ "linear", "convex-kink", "concave-kink" (piecewise linear, kink at 0), "convex", "s-shaped" or "monotone"."""
    if isinstance(activation, nn.Identity):
        return "linear"
    if isinstance(activation, nn.ReLU):
        return "convex-kink"
    if isinstance(activation, nn.LeakyReLU):
        slope = activation.negative_slope
        return "linear" if slope == 1 else "convex-kink" if slope < 1 else "concave-kink"
    if isinstance(activation, nn.ELU) and 0 <= activation.alpha <= 1 or isinstance(activation, nn.CELU):
        return "convex"
    if isinstance(activation, nn.Softplus) and activation.beta > 0:
        return "convex"
    if isinstance(activation, (nn.Tanh, nn.Sigmoid)):
        return "s-shaped"
    return "monotone"


def _pieces(activation: nn.Module) -> tuple[float, ...]:
    """The kinks of a piecewise-linear clamp (ReLU6, Hardtanh, Hardsigmoid); () for the others."""
    if isinstance(activation, nn.ReLU6):
        return (0.0, 6.0)
    if isinstance(activation, nn.Hardtanh):
        return (float(activation.min_val), float(activation.max_val))
    if isinstance(activation, nn.Hardsigmoid):
        return (-3.0, 3.0)
    return ()


def _parts(relaxation: Relaxation) -> tuple[th.Tensor, ...]:
    """The four tensors of a relaxation whose intercepts are tensors (as every one :func:`relax` combines)."""
    return cast("tuple[th.Tensor, ...]", relaxation)


def relax(activation: nn.Module, lower: th.Tensor, upper: th.Tensor) -> Relaxation:
    """Linear lower and upper bounds of ``activation`` on ``[lower, upper]``, element-wise (see the module docstring)."""
    kind = _convexity(activation)
    if kind == "convex-kink":  # ReLU and LeakyReLU with a slope below 1: closed form, no branches
        return _relu_relaxation(lower, upper, float(getattr(activation, "negative_slope", 0.0)))
    if kind == "linear":
        slope = th.full_like(lower, float(getattr(activation, "negative_slope", 1.0)))
        zero = th.zeros_like(lower)
        return Relaxation(slope, zero, slope, zero)
    f_lower, f_upper = activation(lower), activation(upper)
    width = upper - lower
    # A degenerate interval is a point: the constant bounds are exact there, and a chord would divide by ~0.
    flat = width <= 64 * th.finfo(lower.dtype).eps * (1 + lower.abs() + upper.abs())
    chord = (f_upper - f_lower) / th.where(flat, th.ones_like(width), width)
    chord_intercept = f_lower - chord * lower
    zero = th.zeros_like(lower)
    if kind in ("convex-kink", "concave-kink"):
        negative = float(getattr(activation, "negative_slope", 0.0))
        through_origin = th.where(upper >= -lower, th.ones_like(lower), th.full_like(lower, negative))
        if kind == "convex-kink":
            result = Relaxation(through_origin, zero, chord, chord_intercept)
        else:
            result = Relaxation(chord, chord_intercept, through_origin, zero)
    elif kind in ("convex", "s-shaped"):
        middle = (lower + upper) / 2
        tangent = _slope(activation, middle)
        tangent_intercept = activation(middle) - tangent * middle
        convex = Relaxation(tangent, tangent_intercept, chord, chord_intercept)
        if kind == "convex":
            result = convex
        else:  # tanh and sigmoid: convex on z <= 0, concave on z >= 0, constant bounds across 0
            concave = Relaxation(chord, chord_intercept, tangent, tangent_intercept)
            below, above = upper <= 0, lower >= 0
            result = Relaxation(
                *(th.where(below, c, th.where(above, k, constant)) for c, k, constant in
                  zip(_parts(convex), _parts(concave), (zero, f_lower, zero, f_upper), strict=True))
            )  # fmt: skip
    else:  # a clamp or another monotone activation: exact on one linear piece, constant bounds otherwise
        result = Relaxation(zero, f_lower, zero, f_upper)
        kinks = _pieces(activation)
        if kinks:
            inside = (lower >= kinks[0]) & (upper <= kinks[1])
            result = Relaxation(*(th.where(inside, c, r) for c, r in
                                  zip((chord, chord_intercept, chord, chord_intercept), _parts(result),
                                      strict=True)))  # fmt: skip
    return Relaxation(*(th.where(flat, c, r) for c, r in zip((zero, f_lower, zero, f_upper), _parts(result), strict=True)))


def backward(layers: list[Layer], relaxations: list[Relaxation], member: int, coefficients: th.Tensor,
             offset: th.Tensor, roundings: list[Rounding] | None = None) -> tuple[th.Tensor, th.Tensor]:  # fmt: skip
    """Push the linear lower bound ``coefficients @ h_last + offset`` back to the input: ``(A, c)`` with ``A x + c``.

    :param layers: the layers from the input up to the one whose output ``coefficients`` weigh.
    :param relaxations: their relaxations, one per layer, (batch, h) each.
    :param member: the member whose weights to use.
    :param coefficients: (batch, k, h_last), one row per bounded function.
    :param offset: (batch, k).
    :param roundings: the layers' :class:`~sb3_safedqn.robust.layers.Rounding`: the bound then holds for the
        network as float arithmetic computes it, each rounding e entering as a term of magnitude at
        most |coefficient| e (subtracted); the relaxations must then hold on the rounding-aware boxes.
    :return: (batch, k, n_inputs) and (batch, k): for every x in the box the functions are >= ``A x + c``.
    """
    steps = zip(reversed(layers), reversed(relaxations), reversed(roundings) if roundings else [None] * len(layers),
                strict=True)  # fmt: skip
    for layer, relaxation, rounding in steps:
        if rounding is not None and rounding.post is not None:  # what rounding adds to the layer's output
            offset = offset - (coefficients.abs() * rounding.post.unsqueeze(1)).sum(dim=-1)
        positive = th.relu(coefficients)  # relu and a subtraction: cheaper to differentiate than two clamps
        # positive * lower_slope + negative * upper_slope, with negative = coefficients - positive
        through = coefficients * relaxation.upper_slope.unsqueeze(1)
        through = through + positive * (relaxation.lower_slope - relaxation.upper_slope).unsqueeze(1)
        if relaxation.lower_intercept is not None:
            offset = offset + (positive * relaxation.lower_intercept.unsqueeze(1)).sum(dim=-1)
        if relaxation.upper_intercept is not None:
            offset = offset + ((coefficients - positive) * relaxation.upper_intercept.unsqueeze(1)).sum(dim=-1)
        weight = layer.weight[member]
        if rounding is not None:  # what rounding adds to the pre-activation
            offset = offset - (through.abs() * rounding.pre.unsqueeze(1)).sum(dim=-1)
        if layer.bias is not None:
            offset = offset + through @ layer.bias[member, 0]
        previous = through @ weight.T
        if layer.skip is not None:
            previous = previous + coefficients @ layer.skip[member].T
        elif layer.identity_skip:
            previous = previous + coefficients
        coefficients = previous
    return coefficients, offset


def concretize(coefficients: th.Tensor, offset: th.Tensor, box: Box) -> th.Tensor:
    """``min over the box of coefficients @ x + offset``: (batch, k, n) and box (batch, n) -> (batch, k)."""
    return (
        th.bmm(coefficients, box.mid.unsqueeze(-1)).squeeze(-1)
        - th.bmm(coefficients.abs(), box.rad.unsqueeze(-1)).squeeze(-1)
        + offset
    )


def _unstable(activation: nn.Module, pre: Box) -> th.Tensor:
    """The units whose relaxation CROWN's own bounds can tighten: for ReLU and LeakyReLU, those whose interval
    straddles 0 in some sample of the batch; for other activations, every unit."""
    if _convexity(activation) not in ("convex-kink", "concave-kink"):
        return th.arange(pre.mid.shape[1], device=pre.mid.device)
    return th.nonzero(((pre.lower < 0) & (pre.upper > 0)).any(dim=0)).flatten()


class MemberBounds(NamedTuple):
    """One member's relaxations, output boxes (the input box first) and roundings, from :func:`member_bounds`."""

    relaxations: list[Relaxation]
    boxes: list[Box]
    roundings: list[Rounding] | None


def member_bounds(network: NetworkLayers, member: int, box: Box, full: bool, unit: float | None = None) -> MemberBounds:
    """Every layer's relaxation for one member over the input box (batch, n), and the layers' output boxes.

    The pre-activation bounds are IBP's, intersected (``full``) with CROWN's own backward bounds
    from the layers below: CROWN with ``full``, CROWN-IBP's relaxations without.

    :param unit: bound the network as arithmetic of this unit roundoff computes it (each layer's
        :class:`~sb3_safedqn.robust.layers.Rounding` in the boxes and, through ``roundings``, in the backward passes).
    """
    relaxations: list[Relaxation] = []
    roundings: list[Rounding] | None = [] if unit is not None else None
    boxes = [box]
    for index, layer in enumerate(network.layers):
        weight = layer.weight[member]
        bias = None if layer.bias is None else layer.bias[member, 0]
        pre = affine(boxes[-1], weight, bias)
        pre_error = None if unit is None else pre_rounding(layer, boxes[-1], unit, member)
        if pre_error is not None:
            pre = Box(pre.mid, pre.rad + pre_error)
        # The first layer is affine in the input, where IBP is exact. A ReLU-type unit that IBP finds stable
        # (its interval on one side of the kink) is relaxed exactly already: only the unstable ones, over
        # the batch, get CROWN's own bounds.
        units = _unstable(layer.activation, pre) if full and index > 0 else None
        if units is not None and len(units):
            batch, chosen = pre.mid.shape[0], weight.T[units]
            rows = th.cat([chosen, -chosen]).unsqueeze(0).expand(batch, -1, -1)
            offsets = th.zeros(batch, 2 * len(units), dtype=pre.mid.dtype, device=pre.mid.device)
            if bias is not None:
                offsets = offsets + th.cat([bias[units], -bias[units]])
            lowers = concretize(*backward(network.layers[:index], relaxations, member, rows, offsets, roundings), box)
            lower, upper = lowers[:, : len(units)], -lowers[:, len(units) :]
            if pre_error is not None:
                lower, upper = lower - pre_error[:, units], upper + pre_error[:, units]
            lower = th.maximum(pre.lower[:, units], lower)
            upper = th.maximum(th.minimum(pre.upper[:, units], upper), lower)  # both sound: they cross only by rounding
            pre_lower, pre_upper = pre.lower.clone(), pre.upper.clone()
            pre_lower[:, units], pre_upper[:, units] = lower, upper
            pre = Box.of(pre_lower, pre_upper)
        relaxations.append(relax(layer.activation, pre.lower, pre.upper))
        out = activate(layer.activation, pre)
        if layer.skip is not None:
            projected = affine(boxes[-1], layer.skip[member], None)
            out = Box(out.mid + projected.mid, out.rad + projected.rad)
        elif layer.identity_skip:
            out = Box(out.mid + boxes[-1].mid, out.rad + boxes[-1].rad)
        if unit is not None and roundings is not None and pre_error is not None:
            post = post_rounding(layer, boxes[-1], pre, out, unit, member)
            roundings.append(Rounding(pre_error, post))
            if post is not None:
                out = Box(out.mid, out.rad + post)
        boxes.append(out)
    return MemberBounds(relaxations, boxes, roundings)
