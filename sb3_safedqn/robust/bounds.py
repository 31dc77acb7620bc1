"""Bounds of what the decisions of SB3's DQN and of SafeDQN depend on, over boxes of observations: IBP and CROWN.

``auto-lirpa`` would do this for any graph, but its releases pin old torch versions (0.3, the one
on PyPI, needs torch < 1.13, and fails to import with today's numpy), so it cannot be installed
beside this package's torch. The networks here are small and few: MLPs of affine layers and
monotone activations, SafeDQN's stacked members, its residual layers ``act(W x + b) + P x``, and
the dueling heads (:mod:`sb3_safedqn.robust.layers` reads them). Their bounds are written out here.

Two methods (``method=``):

* ``"ibp"``, interval bound propagation: intervals kept as a centre and a radius; an affine layer
  maps them exactly, ``W mid + b +- |W| rad``, and a monotone activation maps the end points;
* ``"crown"``, backward linear relaxations (:mod:`sb3_safedqn.robust.crown`), intersected with
  IBP's bounds, so never looser than them; ``"crown-ibp"`` is CROWN's last pass on IBP's
  intermediate bounds, the cheaper variant CROWN-IBP trains with.

The last layer is not bounded on its own: every quantity the decision depends on (a difference of
two actions' Q-values, an action's Q-value minus the head's mean) is an affine function of the
last hidden layer, and is bounded as one (the "elision of the last layer" of Gowal et al., 2018),
which is much tighter than subtracting two intervals. With CROWN and separate goal and safety
trunks, a difference of total values is bounded jointly through both trunks down to the shared
observation, which IBP cannot do.
"""

from __future__ import annotations

import math
import typing
from collections import defaultdict
from typing import NamedTuple

import torch as th
from gymnasium import spaces
from torch import nn

from sb3_safedqn.robust.crown import BOUND_METHODS, backward, check_method, concretize, member_bounds
from sb3_safedqn.robust.layers import (
    FLOAT32_UNIT,
    FLOAT64_UNIT,
    MONOTONE_ACTIVATIONS,
    Box,
    Head,
    HeadConstants,
    Interval,
    Layer,
    NetworkLayers,
    activation_rounding,
    bias_magnitude,
    cast,
    check_covered,
    gamma,
    head_constants,
    head_error,
    hidden,
    magnitude_product,
    output_magnitude,
    read_network,
)

__all__ = ["BOUND_METHODS", "MONOTONE_ACTIVATIONS", "Interval", "NetworkBounds", "PairBounds", "observation_box"]


def _functional(box: Box, weight: th.Tensor, bias: th.Tensor) -> Interval:
    """Bounds of ``z @ weight + bias`` over the box of z: box (batch, h), weight (h, k), bias (k)."""
    mid = box.mid @ weight + bias
    rad = box.rad @ weight.abs()
    return Interval(mid - rad, mid + rad)


def _pairs(weight: th.Tensor, bias: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Weights (h, n*n) and biases (n*n) of every difference ``f_a - f_j`` (row-major in a, j)."""
    h, n = weight.shape
    return (weight.unsqueeze(2) - weight.unsqueeze(1)).reshape(h, n * n), (bias.unsqueeze(1) - bias.unsqueeze(0)).reshape(-1)


class PairBounds(NamedTuple):
    """Bounds of what a decision depends on, over a box of observations (n = number of actions).

    ``total[i, b, a]`` bounds Q_total(b) - Q_total(a). For a SafeDQN, ``safety[i, a, j]`` bounds
    Q_safety(a) - Q_safety(j), ``safety_vs_mean[i, a]`` bounds Q_safety(a) - mean_j Q_safety(j)
    and ``safety_value[i, a]`` bounds Q_safety(a) itself; they are None for a DQN. ``total`` is None
    when only the safety head was bounded, ``safety_value`` when it was not asked for. Entries
    that were not bounded (a CROWN pass restricted to the chosen actions leaves none of these: IBP
    fills them) are -inf / +inf.
    """

    total: Interval | None
    safety: Interval | None = None
    safety_vs_mean: Interval | None = None
    safety_value: Interval | None = None


def _tighter(first: Interval | None, second: Interval | None, beta: float) -> Interval | None:
    """The intersection of two sound bounds, mixed with the second by ``beta`` (CROWN-IBP's beta CROWN + (1 - beta) IBP)."""
    if first is None or second is None:
        return second
    lower, upper = th.maximum(first.lower, second.lower), th.minimum(first.upper, second.upper)
    if beta < 1.0:
        lower, upper = beta * lower + (1 - beta) * second.lower, beta * upper + (1 - beta) * second.upper
    return Interval(lower, upper)


class _Functions(NamedTuple):
    """The network in a dtype, and the affine functions of the heads' last hidden layers the bounds use: name ->
    weights (h, k) and biases (k,). The pairs are row-major in (a, j): f_a - f_j."""

    network: NetworkLayers
    functions: dict[str, tuple[th.Tensor, th.Tensor]]


class _Signed(NamedTuple):
    """A weight matrix split by sign, for interval arithmetic on end points: [l, u] @ W = [l W+ + u W-, u W+ + l W-]."""

    positive: th.Tensor  # (in, out)
    negative: th.Tensor
    bias: th.Tensor | None  # (out,)


def _split(weight: th.Tensor, bias: th.Tensor | None) -> _Signed:
    return _Signed(weight.clamp(min=0), weight.clamp(max=0), bias)


def _ends(lower: th.Tensor, upper: th.Tensor, signed: _Signed) -> tuple[th.Tensor, th.Tensor]:
    """The exact interval of ``x @ W + b`` over [lower, upper] (batch, in), without gradients, in four kernels."""
    if signed.bias is None:
        low, high = lower @ signed.positive, upper @ signed.positive
    else:
        low, high = th.addmm(signed.bias, lower, signed.positive), th.addmm(signed.bias, upper, signed.positive)
    return low.addmm_(upper, signed.negative), high.addmm_(lower, signed.negative)


class _Constants(NamedTuple):
    """What the rounding bounds need from the weights alone."""

    heads: dict[str, HeadConstants]
    product: float  # magnitude_product
    biases: float  # bias_magnitude
    fan_in: int  # the total fan-in of the layers and heads, plus a few operations


class _LeanLayer(NamedTuple):
    """One layer of the rule's lean pass: weights split by sign, and ``gamma |W|``, ``gamma |b|`` for its rounding."""

    signed: _Signed
    rounding: _Signed  # positive: gamma |W|, bias: gamma |b| (negative unused)
    skip: _Signed | None
    skip_rounding: th.Tensor | None  # gamma |P|
    identity_skip: bool
    activation: nn.Module
    exact: bool  # the activation is evaluated exactly (ReLU, clamps) and has non-negative outputs (ReLU)


class _SafetyIBP(NamedTuple):
    """The safety trunk's layers and its head's functions (pairs, vs_mean, values side by side) for the lean pass."""

    layers: list[_LeanLayer]
    head: _Signed
    head_rounding: _Signed
    sizes: tuple[int, int, int]  # the widths of the pairs, vs_mean and values blocks
    safety_head: Head
    constants: _Constants


class NetworkBounds:
    """Bounds of a DQN ``QNetwork`` or a SafeDQN ``SafeQNetwork`` over boxes of observations.

    Everything that depends on the weights alone (their casts, the heads' difference matrices,
    the norms of the rounding bounds) is computed once per version of the weights, when no
    gradient is asked for (acting, certifying); with gradients (training) it is recomputed, so that
    the bounds stay differentiable.

    :param q_net: the network (``model.q_net``).
    :raises ValueError: for a network or layer these bounds do not cover (a CNN, a Dict observation,
        a non-monotone activation such as GELU or SiLU, an ELU or CELU with a negative alpha,
        DuelingDQNPolicy's head).
    """

    def __init__(self, q_net: nn.Module) -> None:
        check_covered(q_net)
        self.q_net = q_net
        self.multi_head = hasattr(q_net, "stacked_q_values")
        description = read_network(q_net)
        self.n_actions = int(typing.cast(spaces.Discrete, q_net.action_space).n)
        self.aggregation = getattr(q_net, "dueling_aggregation", None)
        self.shared_trunk = self.multi_head and description.n_members == 1
        self._head_members = {name: head.member for name, head in description.heads.items()}
        self.safety_member = self._head_members.get("safety", 0)
        self._parameters = list(q_net.parameters())  # the same objects for the network's life (load and .to() keep them)
        self._functions: dict[th.dtype, tuple[tuple, _Functions]] = {}
        self._safety_ibp: tuple[tuple, _SafetyIBP] | None = None
        self._constants: tuple[tuple, _Constants] | None = None

    # ------------------------------------------------------------------ what depends on the weights alone
    def _version(self) -> tuple:
        return tuple((p.data_ptr(), p._version) for p in self._parameters)

    def prepared(self, dtype: th.dtype) -> _Functions:
        """The network and the heads' functions in ``dtype`` (cached per version of the weights without gradients)."""
        if th.is_grad_enabled():
            return self._prepare(dtype)
        key = self._version()
        cached = self._functions.get(dtype)
        if cached is None or cached[0] != key:
            cached = (key, self._prepare(dtype))
            self._functions[dtype] = cached
        return cached[1]

    def network(self, dtype: th.dtype) -> NetworkLayers:
        """The network's description in ``dtype`` (live parameters in their own dtype)."""
        return self.prepared(dtype).network

    def _prepare(self, dtype: th.dtype) -> _Functions:
        network = cast(read_network(self.q_net), dtype)
        functions: dict[str, tuple[th.Tensor, th.Tensor]] = {}
        for name, head in network.heads.items():
            weight, bias = self._advantages(head)
            functions[f"{name}_pairs"] = _pairs(weight, bias)
            functions[f"{name}_values"] = self._value_weights(head)
            if name == "safety":
                functions["safety_vs_mean"] = (weight - weight.mean(dim=1, keepdim=True), bias - bias.mean())
        if self.shared_trunk:  # one trunk: the total's differences are one affine function of it
            goal, safety = functions["goal_pairs"], functions["safety_pairs"]
            functions["total_pairs"] = (goal[0] + safety[0], goal[1] + safety[1])
        return _Functions(network, functions)

    def constants(self) -> _Constants:
        """The rounding bounds' constants (cached per version of the weights)."""
        key = self._version()
        if self._constants is None or self._constants[0] != key:
            with th.no_grad():
                network = read_network(self.q_net)
                fan_in = sum(layer.weight.shape[1] + layer.weight.shape[2] for layer in network.layers)
                fan_in += sum(sum(head.weight.shape) for head in network.heads.values()) + 4 * self.n_actions + 16
                constants = _Constants(
                    {name: head_constants(head) for name, head in network.heads.items()},
                    magnitude_product(network),
                    bias_magnitude(network),
                    fan_in,
                )
            self._constants = (key, constants)
        return self._constants[1]

    # ------------------------------------------------------------------ IBP
    def boxes(self, low: th.Tensor, high: th.Tensor, dtype: th.dtype = th.float32, members: slice | None = None,
              network: NetworkLayers | None = None, rounding: bool = False) -> list[Box]:  # fmt: skip
        """IBP's boxes, (members, batch, d) each: the input's, then every hidden layer's output.

        :param members: the members to bound (default all; the safety trunk alone for the worst-case rule).
        :param rounding: the boxes also contain the float32 network's values (each layer's rounding added).
        """
        unit = FLOAT32_UNIT if rounding else None
        network = self.network(dtype) if network is None else network
        members = slice(0, network.n_members) if members is None else members
        count = len(range(*members.indices(network.n_members)))
        start = Box.of(low.flatten(1).to(dtype), high.flatten(1).to(dtype))
        boxes = [Box(start.mid.expand(count, -1, -1), start.rad.expand(count, -1, -1))]
        for layer in network.layers:
            sliced = Layer(layer.weight[members], None if layer.bias is None else layer.bias[members], layer.activation,
                           None if layer.skip is None else layer.skip[members], layer.identity_skip)  # fmt: skip
            boxes.append(hidden(sliced, boxes[-1], unit=unit)[1])
        return boxes

    @staticmethod
    def _advantages(head: Head) -> tuple[th.Tensor, th.Tensor]:
        """(h, n) weights and (n,) biases of a head's advantages (a QNetwork's: its Q-values)."""
        return (head.weight[:, 1:], head.bias[1:]) if head.dueling else (head.weight, head.bias)

    def _value_weights(self, head: Head) -> tuple[th.Tensor, th.Tensor]:
        """Weights and biases of a head's Q-values as affine functions of its last hidden layer: (h, n) and (n,),
        or, for max-aggregation dueling, (h, n*n) and (n*n,) of the terms V + A_a - A_j whose min over j is Q_a."""
        weight, bias = self._advantages(head)
        if not head.dueling:
            return weight, bias
        value_w, value_b = head.weight[:, :1], head.bias[:1]
        if self.aggregation == "mean":
            return value_w + weight - weight.mean(dim=1, keepdim=True), value_b + bias - bias.mean()
        pair_w, pair_b = _pairs(weight, bias)
        return value_w + pair_w, value_b + pair_b

    def _values_from(self, interval: Interval, head: Head) -> Interval:
        """Q-value bounds (batch, n) from the bounds of :meth:`_value_weights`' functions."""
        if not head.dueling or self.aggregation == "mean":
            return interval
        batch, n = interval.lower.shape[0], self.n_actions  # Q_a = min_j (V + A_a - A_j): the min of the bounds
        return Interval(interval.lower.view(batch, n, n).amin(dim=2), interval.upper.view(batch, n, n).amin(dim=2))

    def _ibp_pairs(self, prepared: _Functions, latent: Box, safety_only: bool, values: bool) -> PairBounds:
        network, functions = prepared
        n, batch = self.n_actions, latent.mid.shape[1]

        def member(index: int) -> Box:
            return Box(latent.mid[index], latent.rad[index])

        def square(interval: Interval) -> Interval:
            return Interval(interval.lower.view(batch, n, n), interval.upper.view(batch, n, n))

        if not self.multi_head:
            return PairBounds(square(_functional(member(0), *functions["q_pairs"])))
        goal, safety_head = network.heads["goal"], network.heads["safety"]
        local = 0 if safety_only else safety_head.member  # the latent holds the safety member alone then
        safety_box = member(local)
        safety = _functional(safety_box, *functions["safety_pairs"])
        total = None
        if not safety_only:
            if self.shared_trunk:
                total = _functional(member(0), *functions["total_pairs"])
            else:
                goal_pairs = _functional(member(goal.member), *functions["goal_pairs"])
                total = Interval(goal_pairs.lower + safety.lower, goal_pairs.upper + safety.upper)
            total = square(total)
        vs_mean = _functional(safety_box, *functions["safety_vs_mean"])
        value = self._values_from(_functional(safety_box, *functions["safety_values"]), safety_head) if values else None
        return PairBounds(total, square(safety), vs_mean, value)

    # ------------------------------------------------------------------ CROWN
    def _crown_pairs(self, prepared: _Functions, low: th.Tensor, high: th.Tensor, dtype: th.dtype, full: bool,
                     chosen: th.Tensor | None, safety_only: bool, values: bool, unit: float | None) -> PairBounds:  # fmt: skip
        """The pair bounds by CROWN (``full``) or CROWN-IBP; restricted to the rows and columns of ``chosen`` if given."""
        network, functions = prepared
        n = self.n_actions
        box = Box.of(low.flatten(1).to(dtype), high.flatten(1).to(dtype))
        batch = box.mid.shape[0]
        blocks: dict[int, list[tuple[str, th.Tensor, th.Tensor]]] = defaultdict(list)

        def pair_rows(name: str, transpose: bool = False) -> tuple[th.Tensor, th.Tensor]:
            weight, bias = functions[name]
            rows, offsets = weight.T.reshape(n, n, -1), bias.view(n, n)
            if transpose:
                rows, offsets = rows.transpose(0, 1), offsets.T
            if chosen is None:
                return rows.reshape(1, n * n, -1), offsets.reshape(1, n * n)
            return rows[chosen], offsets[chosen]  # (batch, n, h): the chosen action's row of differences

        def both_signs(name: str) -> tuple[th.Tensor, th.Tensor]:
            """Rows for the lower (first n) and upper (last n, negated) bounds; restricted: the lower at ``chosen`` only;
            for the safety head alone (the worst-case rule, which needs lower ends only): the lower ones."""
            weight, bias = functions[name]
            if safety_only:
                return weight.T.unsqueeze(0), bias.unsqueeze(0)
            if chosen is None:
                return th.cat([weight.T, -weight.T]).unsqueeze(0), th.cat([bias, -bias]).unsqueeze(0)
            rows, offsets = weight.T.unsqueeze(0), bias.unsqueeze(0)
            return (th.cat([rows[0, chosen].unsqueeze(1), -rows.expand(batch, -1, -1)], dim=1),
                    th.cat([offsets[0, chosen].unsqueeze(1), -offsets.expand(batch, -1)], dim=1))  # fmt: skip

        def intervals(both: th.Tensor) -> Interval:
            """The bounds of :func:`both_signs`' rows; restricted, the lower bounds off ``chosen`` are -inf."""
            if safety_only:
                return Interval(both, th.full_like(both, math.inf))
            if chosen is None:
                half = both.shape[1] // 2
                return Interval(both[:, :half], -both[:, half:])
            upper = -both[:, 1:]
            one_hot = th.zeros_like(upper, dtype=th.bool).scatter(1, chosen.view(-1, 1), True)
            return Interval(th.where(one_hot, both[:, :1], th.full_like(upper, -math.inf)), upper)

        if not self.multi_head:
            blocks[0].append(("total", *pair_rows("q_pairs")))
        else:
            goal, safety = network.heads["goal"], network.heads["safety"]
            if not safety_only:
                if self.shared_trunk:
                    blocks[0].append(("total", *pair_rows("total_pairs")))
                else:  # separate trunks: the total's lower bound adds both linear bounds before concretizing
                    blocks[goal.member].append(("goal", *pair_rows("goal_pairs")))
            # Restricted to the chosen action a*, a decision's violation needs the lower bounds of its row of safety
            # differences d_{a* j} (their negations are the upper bounds of d_{j a*}), of its vs-mean and value, and
            # the upper bounds of every action's: docs/robustness.md.
            blocks[safety.member].append(("safety", *pair_rows("safety_pairs")))
            blocks[safety.member].append(("vs_mean", *both_signs("safety_vs_mean")))
            if values and not (chosen is not None and safety.dueling and self.aggregation == "max"):
                blocks[safety.member].append(("values", *both_signs("safety_values")))
        linear: dict[str, tuple[th.Tensor, th.Tensor]] = {}
        for member, member_blocks in blocks.items():
            bounds = member_bounds(network, member, box, full, unit)
            rows = th.cat([r.expand(batch, -1, -1) for _, r, _ in member_blocks], dim=1)
            offsets = th.cat([o.expand(batch, -1) for _, _, o in member_blocks], dim=1)
            coefficients, constant = backward(network.layers, bounds.relaxations, member, rows, offsets, bounds.roundings)
            start = 0
            for name, block_rows, _ in member_blocks:
                k = block_rows.shape[1]
                linear[name] = (coefficients[:, start : start + k], constant[:, start : start + k])
                start += k

        def lower_of(*names: str) -> th.Tensor:  # the lower bound of the sum of the named functions, concretized jointly
            return concretize(sum(linear[m][0] for m in names), sum(linear[m][1] for m in names), box)  # type: ignore[arg-type]

        def square(rows: th.Tensor) -> Interval:
            """Lower bounds of differences (restricted: the row d_{a* j}) into (batch, n, n), uppers by antisymmetry."""
            if chosen is None:
                lower = rows.view(batch, n, n)
            else:  # row chosen[i] of sample i is rows[i]; the rest unbounded
                one_hot = th.zeros((batch, n), dtype=th.bool, device=rows.device).scatter(1, chosen.view(-1, 1), True)
                lower = th.where(one_hot.unsqueeze(2), rows.unsqueeze(1), rows.new_full((batch, n, n), -math.inf))
            return Interval(lower, -lower.transpose(1, 2))

        if not self.multi_head:
            return PairBounds(square(lower_of("total")))
        safety_pairs = square(lower_of("safety"))
        total = None
        if not safety_only:
            total = square(lower_of("total") if self.shared_trunk else lower_of("goal", "safety"))
        vs_mean_interval = intervals(lower_of("vs_mean"))
        value = None
        if values:
            head = network.heads["safety"]
            if chosen is not None and head.dueling and self.aggregation == "max":  # min over j of n*n terms: all of them
                value = None
            else:
                value = self._values_from(intervals(lower_of("values")), head)
        return PairBounds(total, safety_pairs, vs_mean_interval, value)

    # ------------------------------------------------------------------ the public bounds
    def pair_bounds(self, low: th.Tensor, high: th.Tensor, dtype: th.dtype = th.float32, method: str = "ibp",
                    chosen: th.Tensor | None = None, beta: float = 1.0, safety_only: bool = False,
                    values: bool = True, rounding: bool = False) -> PairBounds:  # fmt: skip
        """Bounds over the boxes ``[low, high]`` (batch, *obs_shape), differentiable in the network's weights.

        Every difference of two actions' values of one head is an affine function of its trunk's
        last hidden layer, whatever the dueling aggregation (the baseline cancels), and the total's
        differences add the two heads' (one affine function of the shared trunk when there is one).

        :param method: ``"ibp"``, ``"crown"`` or ``"crown-ibp"`` (module docstring).
        :param chosen: (batch,) actions: with CROWN, bound only the differences in their rows and
            columns (what a decision's violation needs: :class:`~sb3_safedqn.robust.DecisionBounds`);
            IBP's bounds fill the rest.
        :param beta: CROWN-IBP's mixture, ``beta * CROWN + (1 - beta) * IBP`` (in [0, 1]; 1: CROWN's alone).
        :param safety_only: bound the safety head only (``total`` is None): what the worst-case rule needs. CROWN
            then bounds the lower ends of Q_safety and of its vs-mean only (all the rule needs); their upper
            ends are IBP's.
        :param values: also bound Q_safety itself (``safety_value``).
        :param rounding: bound the network's last hidden layers as float32 computes them (each
            layer's rounding added, per unit, from the magnitudes the bounds allow), so that the
            bounds of the affine functions of those layers hold for the float32 network's; what the
            heads' own arithmetic adds is :meth:`decision_error`. For certificates: certify and the
            worst-case rule use it.
        """
        return self._pair_bounds(low, high, dtype, method, chosen, beta, safety_only, values, rounding)[0]

    def _pair_bounds(self, low: th.Tensor, high: th.Tensor, dtype: th.dtype, method: str, chosen: th.Tensor | None,
                     beta: float, safety_only: bool, values: bool, rounding: bool = False
                     ) -> tuple[PairBounds, list[Box], slice]:  # fmt: skip
        """:meth:`pair_bounds`, with IBP's boxes and the members they hold."""
        check_method(method)
        prepared = self.prepared(dtype)
        network = prepared.network
        members = slice(0, network.n_members)
        if safety_only and self.multi_head:
            members = slice(self.safety_member, self.safety_member + 1)
        boxes = self.boxes(low, high, dtype, members, network, rounding)
        ibp = self._ibp_pairs(prepared, boxes[-1], safety_only, values)
        if method == "ibp" or beta == 0.0:
            return ibp, boxes, members
        unit = FLOAT32_UNIT if rounding else None
        crown = self._crown_pairs(prepared, low, high, dtype, method == "crown", chosen, safety_only, values, unit)
        return PairBounds(*(_tighter(c, i, beta) for c, i in zip(crown, ibp, strict=True))), boxes, members

    def safety_bounds(self, low: th.Tensor, high: th.Tensor, method: str = "ibp", threshold_offset: float = 0.0
                      ) -> tuple[PairBounds, float]:  # fmt: skip
        """The safety head's pair bounds over the boxes for the float32 network (no gradients), and the slack a
        decision on them must clear: what the safety head's and the threshold's own arithmetic can add, twice
        (:meth:`decision_error`), and the bounds' own rounding (the largest over the batch).

        This is what the worst-case rule computes at every decision. With IBP it takes a lean path:
        end points and sign-split weights (cached per version of the weights) in float32, the
        network's own arithmetic. An end point there is a dot product of 2n terms, within
        gamma_{2n+1} (|W| |h| + |b|) of its exact value; each layer is widened by
        gamma_{3n+4} (|W| |h| + |b|), which covers that and the float32 network's own rounding
        (gamma_{n+1}), and the widening's arithmetic. CROWN's runs in float64 with the rounding-aware
        bounds of :meth:`pair_bounds`, and adds :meth:`bound_error`.
        """
        with th.no_grad():
            if method == "ibp":
                return self._safety_ibp_bounds(low.flatten(1).float(), high.flatten(1).float(), threshold_offset)
            pairs, boxes, members = self._pair_bounds(low, high, th.float64, method, None, 1.0, True, True, rounding=True)
            error = self.decision_error(low, high, threshold_offset, boxes, members)
            return pairs, float(2 * error.amax() + 2 * self.bound_error(low, high).amax())

    def _prepare_safety_ibp(self) -> _SafetyIBP:
        key = self._version()
        if self._safety_ibp is None or self._safety_ibp[0] != key:
            network, functions = self.prepared(th.float32)
            member = self.safety_member
            layers = []
            for layer in network.layers:
                weight = layer.weight[member]
                fan_in = weight.shape[0]
                scale = gamma(3 * fan_in + 4, FLOAT32_UNIT) * (1 + 2 * gamma(fan_in + 2, FLOAT32_UNIT))
                bias = None if layer.bias is None else layer.bias[member, 0]
                rounding = _Signed(scale * weight.abs(), weight.new_zeros(()), None if bias is None else scale * bias.abs())
                skip = None if layer.skip is None else _split(layer.skip[member], None)
                skip_rounding = None if layer.skip is None else scale * layer.skip[member].abs()
                exact = type(layer.activation) is nn.ReLU
                layers.append(_LeanLayer(_split(weight, bias), rounding, skip, skip_rounding, layer.identity_skip,
                                         layer.activation, exact))  # fmt: skip
            blocks = [functions[name] for name in ("safety_pairs", "safety_vs_mean", "safety_values")]
            weight, bias = th.cat([w for w, _ in blocks], dim=1), th.cat([b for _, b in blocks])
            scale = gamma(2 * weight.shape[0] + 4, FLOAT32_UNIT) * (1 + 2 * gamma(weight.shape[0] + 2, FLOAT32_UNIT))
            head_rounding = _Signed(scale * weight.abs(), weight.new_zeros(()), scale * bias.abs())
            sizes = tuple(w.shape[1] for w, _ in blocks)
            prepared = _SafetyIBP(layers, _split(weight, bias), head_rounding, sizes, network.heads["safety"],  # type: ignore[arg-type]
                                  self.constants())  # fmt: skip
            self._safety_ibp = (key, prepared)
        return self._safety_ibp[1]

    def _safety_ibp_bounds(self, lower: th.Tensor, upper: th.Tensor, threshold_offset: float) -> tuple[PairBounds, float]:
        """IBP of the safety head on end points (float32, (batch, n_inputs)), rounding-aware: the bounds of
        :meth:`pair_bounds` with ``safety_only``, IBP and ``rounding``, and their slack (:meth:`safety_bounds`)."""
        prepared = self._prepare_safety_ibp()
        magnitude = th.maximum(lower.abs(), upper.abs())
        for layer in prepared.layers:
            pre_lower, pre_upper = _ends(lower, upper, layer.signed)
            widening = th.addmm(layer.rounding.bias, magnitude, layer.rounding.positive) if layer.rounding.bias is not None \
                else magnitude @ layer.rounding.positive  # fmt: skip
            pre_lower.sub_(widening)
            pre_upper.add_(widening)
            function = th.relu if layer.exact else layer.activation
            new_lower, new_upper = function(pre_lower), function(pre_upper)
            if not layer.exact:  # the activation's own rounding (k u (|f| + c), with k u <= 16 u)
                k, constant = activation_rounding(layer.activation)
                if k:
                    spread = 2 * k * FLOAT32_UNIT * (th.maximum(new_lower.abs(), new_upper.abs()) + constant)
                    new_lower, new_upper = new_lower - spread, new_upper + spread
            if layer.skip is not None or layer.identity_skip:
                if layer.skip is not None:
                    skip_lower, skip_upper = _ends(lower, upper, layer.skip)
                    skip_widening = magnitude @ typing.cast(th.Tensor, layer.skip_rounding)  # set with the skip
                    skip_lower, skip_upper = skip_lower - skip_widening, skip_upper + skip_widening
                else:
                    skip_lower, skip_upper = lower, upper
                new_lower, new_upper = new_lower + skip_lower, new_upper + skip_upper
                addition = 4 * FLOAT32_UNIT * th.maximum(new_lower.abs(), new_upper.abs())  # the addition, both passes
                new_lower, new_upper = new_lower - addition, new_upper + addition
            lower, upper = new_lower, new_upper
            magnitude = upper if layer.exact and layer.skip is None and not layer.identity_skip else \
                th.maximum(lower.abs(), upper.abs())  # fmt: skip
        head_lower, head_upper = _ends(lower, upper, prepared.head)
        head_bias = typing.cast(th.Tensor, prepared.head_rounding.bias)  # the heads' functions all have biases
        widening = th.addmm(head_bias, magnitude, prepared.head_rounding.positive)
        head_lower.sub_(widening)
        head_upper.add_(widening)
        n, batch = self.n_actions, lower.shape[0]
        pairs, vs_mean, values = prepared.sizes
        safety = Interval(head_lower[:, :pairs].view(batch, n, n), head_upper[:, :pairs].view(batch, n, n))
        vs_mean_interval = Interval(head_lower[:, pairs : pairs + vs_mean], head_upper[:, pairs : pairs + vs_mean])
        value = self._values_from(Interval(head_lower[:, pairs + vs_mean:], head_upper[:, pairs + vs_mean:]),
                                  prepared.safety_head)  # fmt: skip
        head = prepared.constants.heads["safety"]
        error = self._decision_error({"safety": output_magnitude(head, magnitude)}, threshold_offset, prepared.constants)
        return PairBounds(None, safety, vs_mean_interval, value), 2 * error

    def q_bounds(self, low: th.Tensor, high: th.Tensor, dtype: th.dtype = th.float32, method: str = "ibp",
                 rounding: bool = False) -> dict[str, Interval]:  # fmt: skip
        """Bounds of each head's Q-values over the boxes: ``"total"``, and ``"goal"`` and ``"safety"`` for a SafeDQN.

        :param rounding: the bounds hold for the float32 network's Q-values (every layer's rounding
            and the heads' own, :meth:`decision_error`, added).
        """
        check_method(method)
        prepared = self.prepared(dtype)
        network = prepared.network
        unit = FLOAT32_UNIT if rounding else None
        latent = self.boxes(low, high, dtype, network=network, rounding=rounding)[-1]
        bounds: dict[str, Interval] = {}
        heads = {"total": "q"} if not self.multi_head else {"goal": "goal", "safety": "safety"}
        box = Box.of(low.flatten(1).to(dtype), high.flatten(1).to(dtype))
        for name, head_name in heads.items():
            head = network.heads[head_name]
            weight, bias = prepared.functions[f"{head_name}_values"]
            bounds[name] = self._values_from(_functional(Box(latent.mid[head.member], latent.rad[head.member]), weight, bias),
                                             head)  # fmt: skip
            if method != "ibp":
                member = member_bounds(network, head.member, box, method == "crown", unit)
                rows, offsets = th.cat([weight.T, -weight.T]).unsqueeze(0), th.cat([bias, -bias]).unsqueeze(0)
                batch = box.mid.shape[0]
                coefficients, constant = backward(network.layers, member.relaxations, head.member, rows.expand(batch, -1, -1),
                                                  offsets.expand(batch, -1), member.roundings)  # fmt: skip
                both = concretize(coefficients, constant, box)
                half = both.shape[1] // 2
                crown = self._values_from(Interval(both[:, :half], -both[:, half:]), head)
                bounds[name] = _tighter(crown, bounds[name], 1.0)  # type: ignore[assignment]
        if rounding:  # the heads' own arithmetic, per head (the total's sum rounds once more)
            constants = self.constants()
            for name, head_name in heads.items():
                index = network.heads[head_name].member
                magnitude = output_magnitude(constants.heads[head_name], latent.mid[index].abs() + latent.rad[index])
                error = head_error(constants.heads[head_name], magnitude)[0]
                bounds[name] = Interval(bounds[name].lower - error, bounds[name].upper + error)
        if self.multi_head:
            total = Interval(bounds["goal"].lower + bounds["safety"].lower, bounds["goal"].upper + bounds["safety"].upper)
            if rounding:
                spread = FLOAT32_UNIT * th.maximum(total.lower.abs(), total.upper.abs())
                total = Interval(total.lower - spread, total.upper + spread)
            bounds["total"] = total
        return bounds

    # ------------------------------------------------------------------ rounding
    def decision_error(self, low: th.Tensor, high: th.Tensor, threshold_offset: float = 0.0,
                       boxes: list[Box] | None = None, members: slice | None = None) -> th.Tensor:  # fmt: skip
        """What the heads' own float32 arithmetic can add to any decision quantity, (batch,) float64.

        With the rounding-aware bounds (``rounding=True``), every affine function of the last
        hidden layers (an action's value, a difference of two) holds for the float32 network's
        hidden layers; its heads then round once more: the output layer (gamma_{h+1} (|W| |h| + |b|)),
        the dueling combination, the total's sum and the threshold's arithmetic (a mean, a
        quantile's interpolation, max - tau; ``threshold_offset``: the largest |constant| the rule
        adds). This bounds |float32 value - exact value at the float32 hidden layers| for every Q-value,
        total and the threshold, from the largest |value| of the last hidden layers in the boxes (the
        largest over the batch). Large hidden units that cancel raise it, as they raise the rounding.

        :param boxes: rounding-aware float64 boxes over ``[low, high]`` for the members ``members``, if at hand;
            with only the safety trunk's, the bound covers the safety head and the threshold.
        """
        with th.no_grad():
            if boxes is None:
                boxes, members = self.boxes(low, high, th.float64, rounding=True), None
            members = slice(0, boxes[0].mid.shape[0]) if members is None else members
            latent = boxes[-1]
            constants = self.constants()
            magnitude = latent.mid.abs() + latent.rad  # (members, batch, h)
            by_head = {}
            for name, member in self._head_members.items():
                if members.start <= member < members.stop:
                    by_head[name] = output_magnitude(constants.heads[name], magnitude[member - members.start])
            worst = self._decision_error(by_head, threshold_offset, constants)
            return th.full((low.shape[0],), worst, dtype=th.float64, device=low.device)

    def _decision_error(self, magnitudes: dict[str, float], threshold_offset: float, constants: _Constants | None = None
                        ) -> float:  # fmt: skip
        """:meth:`decision_error` from the heads' :func:`~.layers.output_magnitude` (by head name)."""
        constants = self.constants() if constants is None else constants
        unit, n = FLOAT32_UNIT, self.n_actions
        errors, sizes = {}, {}
        for name, magnitude in magnitudes.items():
            errors[name], sizes[name] = head_error(constants.heads[name], magnitude, unit)
        if not self.multi_head:
            return errors["q"]
        safety = errors["safety"]
        worst = max(safety, 3 * safety + gamma(n + 9, unit) * (3 * sizes["safety"] + abs(threshold_offset)))
        if "goal" in errors:
            total = errors["goal"] + safety + unit * (sizes["goal"] + sizes["safety"])
            worst = max(worst, errors["goal"], total)
        return worst

    def bound_error(self, low: th.Tensor, high: th.Tensor) -> th.Tensor:
        """How far float64 rounding can move a float64 IBP or CROWN bound over the boxes, (batch,) float64.

        gamma_k (k: the total fan-in of the layers and heads, plus a few operations) times the
        magnitude of every intermediate product (:func:`~sb3_safedqn.robust.layers.magnitude_product`
        times the inputs' and biases' magnitudes): negligible beside :meth:`rounding_error` for any
        network of sane scale, but part of a sound certificate.
        """
        with th.no_grad():
            constants = self.constants()
            inputs = th.maximum(low.flatten(1).double().abs(), high.flatten(1).double().abs()).amax(dim=1)
            return gamma(constants.fan_in, FLOAT64_UNIT) * constants.product * (1.0 + inputs + constants.biases)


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
