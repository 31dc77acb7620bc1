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
from collections import defaultdict
from typing import NamedTuple

import torch as th
from torch import nn

from sb3_safedqn.robust.crown import BOUND_METHODS, backward, check_method, concretize, member_bounds
from sb3_safedqn.robust.layers import (
    FLOAT32_UNIT,
    FLOAT64_UNIT,
    MONOTONE_ACTIVATIONS,
    Box,
    Head,
    Interval,
    Layer,
    NetworkLayers,
    bias_magnitude,
    cast,
    check_covered,
    forward_error,
    gamma,
    head_error,
    hidden,
    magnitude_product,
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


class NetworkBounds:
    """Bounds of a DQN ``QNetwork`` or a SafeDQN ``SafeQNetwork`` over boxes of observations.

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
        self.n_actions = int(q_net.action_space.n)
        self.aggregation = getattr(q_net, "dueling_aggregation", None)
        self.shared_trunk = self.multi_head and description.n_members == 1
        self._cache: tuple[tuple, NetworkLayers] | None = None

    # ------------------------------------------------------------------ the network, in a dtype
    def network(self, dtype: th.dtype) -> NetworkLayers:
        """The network's description in ``dtype``: live parameters in their own dtype, a cached copy in another."""
        live = read_network(self.q_net)
        parameters = list(self.q_net.parameters())
        if not parameters or parameters[0].dtype == dtype or th.is_grad_enabled():
            return cast(live, dtype)
        key = (dtype, *((p.data_ptr(), p._version) for p in parameters))
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, cast(live, dtype))
        return self._cache[1]

    @property
    def safety_member(self) -> int:
        """The member of the stacked trunks that feeds the safety head (0 with a shared trunk, and for a DQN)."""
        return read_network(self.q_net).heads["safety"].member if self.multi_head else 0

    # ------------------------------------------------------------------ IBP
    def boxes(self, low: th.Tensor, high: th.Tensor, dtype: th.dtype = th.float32, members: slice | None = None,
              network: NetworkLayers | None = None) -> list[Box]:  # fmt: skip
        """IBP's boxes, (members, batch, d) each: the input's, then every hidden layer's output.

        :param members: the members to bound (default all; the safety trunk alone for the worst-case rule).
        """
        network = self.network(dtype) if network is None else network
        members = slice(0, network.n_members) if members is None else members
        count = len(range(*members.indices(network.n_members)))
        start = Box.of(low.flatten(1).to(dtype), high.flatten(1).to(dtype))
        boxes = [Box(start.mid.expand(count, -1, -1), start.rad.expand(count, -1, -1))]
        for layer in network.layers:
            sliced = Layer(layer.weight[members], None if layer.bias is None else layer.bias[members], layer.activation,
                           None if layer.skip is None else layer.skip[members], layer.identity_skip)  # fmt: skip
            boxes.append(hidden(sliced, boxes[-1])[1])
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

    def _ibp_pairs(self, network: NetworkLayers, latent: Box, safety_only: bool, values: bool) -> PairBounds:
        n, batch = self.n_actions, latent.mid.shape[1]

        def member(index: int) -> Box:
            return Box(latent.mid[index], latent.rad[index])

        def square(interval: Interval) -> Interval:
            return Interval(interval.lower.view(batch, n, n), interval.upper.view(batch, n, n))

        if not self.multi_head:
            return PairBounds(square(_functional(member(0), *_pairs(*self._advantages(network.heads["q"])))))
        goal, safety_head = network.heads["goal"], network.heads["safety"]
        local = 0 if safety_only else safety_head.member  # the latent holds the safety member alone then
        safety_box = member(local)
        safety_w, safety_b = _pairs(*self._advantages(safety_head))
        safety = _functional(safety_box, safety_w, safety_b)
        total = None
        if not safety_only:
            goal_w, goal_b = _pairs(*self._advantages(goal))
            if self.shared_trunk:  # one trunk: the sum is one affine function of it
                total = _functional(member(0), goal_w + safety_w, goal_b + safety_b)
            else:
                goal_pairs = _functional(member(goal.member), goal_w, goal_b)
                total = Interval(goal_pairs.lower + safety.lower, goal_pairs.upper + safety.upper)
            total = square(total)
        weight, bias = self._advantages(safety_head)
        vs_mean = _functional(safety_box, weight - weight.mean(dim=1, keepdim=True), bias - bias.mean())
        value = self._values_from(_functional(safety_box, *self._value_weights(safety_head)), safety_head) if values else None
        return PairBounds(total, square(safety), vs_mean, value)

    # ------------------------------------------------------------------ CROWN
    def _crown_pairs(self, network: NetworkLayers, low: th.Tensor, high: th.Tensor, dtype: th.dtype, full: bool,
                     chosen: th.Tensor | None, safety_only: bool, values: bool) -> PairBounds:  # fmt: skip
        """The pair bounds by CROWN (``full``) or CROWN-IBP; restricted to the rows and columns of ``chosen`` if given."""
        n = self.n_actions
        box = Box.of(low.flatten(1).to(dtype), high.flatten(1).to(dtype))
        batch = box.mid.shape[0]
        blocks: dict[int, list[tuple[str, th.Tensor, th.Tensor]]] = defaultdict(list)

        def pair_rows(head: Head, transpose: bool = False) -> tuple[th.Tensor, th.Tensor]:
            weight, bias = _pairs(*self._advantages(head))
            rows, offsets = weight.T.reshape(n, n, -1), bias.view(n, n)
            if transpose:
                rows, offsets = rows.transpose(0, 1), offsets.T
            if chosen is None:
                return rows.reshape(1, n * n, -1), offsets.reshape(1, n * n)
            return rows[chosen], offsets[chosen]  # (batch, n, h): the chosen action's row of differences

        def both_signs(weight: th.Tensor, bias: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
            return th.cat([weight.T, -weight.T]).unsqueeze(0), th.cat([bias, -bias]).unsqueeze(0)

        if not self.multi_head:
            head = network.heads["q"]
            blocks[0].append(("total", *pair_rows(head)))
        else:
            goal, safety = network.heads["goal"], network.heads["safety"]
            safety_rows = pair_rows(safety)
            if not safety_only:
                goal_rows = pair_rows(goal)
                if self.shared_trunk:
                    blocks[0].append(("total", goal_rows[0] + safety_rows[0], goal_rows[1] + safety_rows[1]))
                else:
                    blocks[goal.member].append(("goal", *goal_rows))
            blocks[safety.member].append(("safety", *safety_rows))
            if chosen is not None:
                blocks[safety.member].append(("safety_columns", *pair_rows(safety, transpose=True)))
            weight, bias = self._advantages(safety)
            vs_mean_rows = both_signs(weight - weight.mean(dim=1, keepdim=True), bias - bias.mean())
            blocks[safety.member].append(("vs_mean", *vs_mean_rows))
            if values:
                blocks[safety.member].append(("values", *both_signs(*self._value_weights(safety))))
        linear: dict[str, tuple[th.Tensor, th.Tensor]] = {}
        for member, member_blocks in blocks.items():
            relaxations = member_bounds(network, member, box, full).relaxations
            rows = th.cat([r.expand(batch, -1, -1) for _, r, _ in member_blocks], dim=1)
            offsets = th.cat([o.expand(batch, -1) for _, _, o in member_blocks], dim=1)
            coefficients, constant = backward(network.layers, relaxations, member, rows, offsets)
            start = 0
            for name, block_rows, _ in member_blocks:
                k = block_rows.shape[1]
                linear[name] = (coefficients[:, start:start + k], constant[:, start:start + k])
                start += k

        def lower_of(*names: str) -> th.Tensor:  # the lower bound of the sum of the named functions, concretized jointly
            return concretize(sum(linear[m][0] for m in names), sum(linear[m][1] for m in names), box)  # type: ignore[arg-type]

        def square(rows: th.Tensor, columns: th.Tensor | None = None) -> Interval:
            """Lower bounds of differences (rows: d_{a*j}; columns: d_{j a*}) into (batch, n, n), uppers by antisymmetry."""
            if chosen is None:
                lower = rows.view(batch, n, n)
            else:  # row chosen[i] of sample i is rows[i], column chosen[i] is columns[i]; the rest unbounded
                one_hot = th.zeros((batch, n), dtype=th.bool, device=rows.device).scatter(1, chosen.view(-1, 1), True)
                lower = th.where(one_hot.unsqueeze(2), rows.unsqueeze(1), rows.new_full((batch, n, n), -math.inf))
                if columns is not None:
                    lower = th.where(one_hot.unsqueeze(1), columns.unsqueeze(2), lower)
            return Interval(lower, -lower.transpose(1, 2))

        if not self.multi_head:
            return PairBounds(square(lower_of("total")))
        safety_pairs = square(lower_of("safety"), lower_of("safety_columns") if chosen is not None else None)
        total = None
        if not safety_only:
            total = square(lower_of("total") if self.shared_trunk else lower_of("goal", "safety"))
        vs_mean = lower_of("vs_mean")
        vs_mean_interval = Interval(vs_mean[:, :n], -vs_mean[:, n:])
        value = None
        if values:
            both = lower_of("values")
            half = both.shape[1] // 2
            value = self._values_from(Interval(both[:, :half], -both[:, half:]), network.heads["safety"])
        return PairBounds(total, safety_pairs, vs_mean_interval, value)

    # ------------------------------------------------------------------ the public bounds
    def pair_bounds(self, low: th.Tensor, high: th.Tensor, dtype: th.dtype = th.float32, method: str = "ibp",
                    chosen: th.Tensor | None = None, beta: float = 1.0, safety_only: bool = False,
                    values: bool = True) -> PairBounds:  # fmt: skip
        """Bounds over the boxes ``[low, high]`` (batch, *obs_shape), differentiable in the network's weights.

        Every difference of two actions' values of one head is an affine function of its trunk's
        last hidden layer, whatever the dueling aggregation (the baseline cancels), and the total's
        differences add the two heads' (one affine function of the shared trunk when there is one).

        :param method: ``"ibp"``, ``"crown"`` or ``"crown-ibp"`` (module docstring).
        :param chosen: (batch,) actions: with CROWN, bound only the differences in their rows and
            columns (what a decision's violation needs: :class:`~sb3_safedqn.robust.DecisionBounds`);
            IBP's bounds fill the rest.
        :param beta: CROWN-IBP's mixture, ``beta * CROWN + (1 - beta) * IBP`` (in [0, 1]; 1: CROWN's alone).
        :param safety_only: bound the safety head only (``total`` is None): what the worst-case rule needs.
        :param values: also bound Q_safety itself (``safety_value``).
        """
        check_method(method)
        network = self.network(dtype)
        members = None
        if safety_only and self.multi_head:
            member = network.heads["safety"].member
            members = slice(member, member + 1)
        latent = self.boxes(low, high, dtype, members, network)[-1]
        ibp = self._ibp_pairs(network, latent, safety_only, values)
        if method == "ibp" or beta == 0.0:
            return ibp
        crown = self._crown_pairs(network, low, high, dtype, method == "crown", chosen, safety_only, values)
        return PairBounds(*(_tighter(c, i, beta) for c, i in zip(crown, ibp, strict=True)))

    def q_bounds(self, low: th.Tensor, high: th.Tensor, dtype: th.dtype = th.float32, method: str = "ibp"
                 ) -> dict[str, Interval]:  # fmt: skip
        """Bounds of each head's Q-values over the boxes: ``"total"``, and ``"goal"`` and ``"safety"`` for a SafeDQN."""
        check_method(method)
        network = self.network(dtype)
        latent = self.boxes(low, high, dtype, network=network)[-1]
        bounds: dict[str, Interval] = {}
        heads = {"total": network.heads["q"]} if not self.multi_head else {k: network.heads[k] for k in ("goal", "safety")}
        for name, head in heads.items():
            box = Box(latent.mid[head.member], latent.rad[head.member])
            bounds[name] = self._values_from(_functional(box, *self._value_weights(head)), head)
        if method != "ibp":
            box = Box.of(low.flatten(1).to(dtype), high.flatten(1).to(dtype))
            for name, head in heads.items():
                relaxations = member_bounds(network, head.member, box, method == "crown").relaxations
                weight, bias = self._value_weights(head)
                rows, offsets = th.cat([weight.T, -weight.T]).unsqueeze(0), th.cat([bias, -bias]).unsqueeze(0)
                batch = box.mid.shape[0]
                coefficients, constant = backward(network.layers, relaxations, head.member, rows.expand(batch, -1, -1),
                                                  offsets.expand(batch, -1))  # fmt: skip
                both = concretize(coefficients, constant, box)
                half = both.shape[1] // 2
                crown = self._values_from(Interval(both[:, :half], -both[:, half:]), head)
                bounds[name] = _tighter(crown, bounds[name], 1.0)  # type: ignore[assignment]
        if self.multi_head:
            bounds["total"] = Interval(
                bounds["goal"].lower + bounds["safety"].lower, bounds["goal"].upper + bounds["safety"].upper
            )
        return bounds

    # ------------------------------------------------------------------ rounding
    def rounding_error(self, low: th.Tensor, high: th.Tensor, threshold_offset: float = 0.0) -> th.Tensor:
        """How far float32 arithmetic can move any decision quantity at a point of the boxes, (batch,) float64.

        A bound on |float32 value - exact value| for every Q-value of every head, every total, and
        the threshold (``threshold_offset``: the largest |constant| its rule adds, a margin's tau or a
        fixed threshold), at any observation in the box, and for a float32 IBP pass over the box:
        :func:`~sb3_safedqn.robust.layers.forward_error` from the layers' magnitudes, then the heads,
        the dueling combination, the total's sum and the threshold's arithmetic (a mean, a quantile's
        interpolation, max - tau), each adding its rounding. Large hidden units that cancel in the
        output raise it, as they raise the actual rounding.
        """
        with th.no_grad():
            network = cast(read_network(self.q_net), th.float64)
            boxes = self.boxes(low, high, th.float64, network=network)
            n, unit = self.n_actions, FLOAT32_UNIT
            errors, magnitudes = {}, {}
            for name, head in network.heads.items():
                member_boxes = [Box(b.mid[head.member], b.rad[head.member]) for b in boxes]
                latent = member_boxes[-1]
                errors[name], magnitudes[name] = head_error(
                    head, forward_error(network, head.member, member_boxes, unit), latent.magnitude, unit
                )
            if not self.multi_head:
                return errors["q"]
            total = errors["goal"] + errors["safety"] + unit * (magnitudes["goal"] + magnitudes["safety"])
            threshold = 3 * errors["safety"] + gamma(n + 9, unit) * (3 * magnitudes["safety"] + abs(threshold_offset))
            return th.stack([errors["goal"], errors["safety"], total, threshold]).amax(dim=0)

    def bound_error(self, low: th.Tensor, high: th.Tensor) -> th.Tensor:
        """How far float64 rounding can move a float64 IBP or CROWN bound over the boxes, (batch,) float64.

        gamma_k (k: the total fan-in of the layers and heads, plus a few operations) times the
        magnitude of every intermediate product (:func:`~sb3_safedqn.robust.layers.magnitude_product`
        times the inputs' and biases' magnitudes): negligible beside :meth:`rounding_error` for any
        network of sane scale, but part of a sound certificate.
        """
        with th.no_grad():
            network = read_network(self.q_net)
            fan_in = sum(layer.weight.shape[1] + layer.weight.shape[2] for layer in network.layers)
            fan_in += sum(sum(head.weight.shape) for head in network.heads.values()) + 4 * self.n_actions + 16
            inputs = th.maximum(low.flatten(1).double().abs(), high.flatten(1).double().abs()).amax(dim=1)
            scale = magnitude_product(network) * (1.0 + inputs + bias_magnitude(network))
            return gamma(fan_in, FLOAT64_UNIT) * scale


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
