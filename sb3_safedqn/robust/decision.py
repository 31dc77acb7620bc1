"""The decision of a DQN or a SafeDQN, as robust training and certification see it.

For a model with one Q-function (SB3's DQN, ``RobustDQN``) the action is a* = argmax_a Q(x, a),
and it cannot flip within the ball B around x when, for every b != a*,
``max_{x' in B} Q(x', b) - Q(x', a*) < 0``.

For a SafeDQN the action is the safety rule's: a* = argmax_{a in S(x)} Q_total(x, a), with the safe
set S(x) = {a : m_a(x) >= 0} and m_a(x) = Q_safety(x, a) - delta(x) the action's margin to the
threshold. a* is the action at every x' in B when

1. a* stays safe: ``min_{x'} m_{a*}(x') >= 0``; and
2. every other action b either stays unsafe (``max_{x'} m_b(x') < 0``) or stays below a* in
   total value (``max_{x'} Q_total(x', b) - Q_total(x', a*) < 0``).

Both are summed up in one number, the decision's *violation*

    R(x) = max( -min m_{a*},  max_{b != a*} min( max [Q_total(b) - Q_total(a*)],  max m_b ) )

(the min and max over x' in B): R < 0 proves the action. At a single point x' the same
expression with the values at x' is the violation there; robust training pushes its worst case
(found by PGD) or its interval bound (IBP) below -kappa. With a fixed threshold the safe set may
be empty; the action is then argmax Q_safety, and it stays so while every action stays unsafe and
a* keeps the largest safety value: R = max( max_b max m_b, max_{b != a*} max [Q_safety(b) - Q_safety(a*)] ).
See docs/robustness.md for the derivation and for how each threshold rule is bounded.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch as th
from gymnasium import spaces

from sb3_safedqn.attacks.scores import ScoreAdapter, find_adapter
from sb3_safedqn.common.safety import GOAL, SAFETY, ThresholdRule, safe_actions
from sb3_safedqn.robust.bounds import Interval, NetworkBounds, PairBounds

#: The parts of the decision's violation robust training can push down: all of R (``"decision"``: the
#: action cannot change), or its first condition only (``"safety"``: the chosen action stays safe, whatever
#: the other actions do; the goal head may still change the action among the safe ones).
VIOLATION_PARTS = ("decision", "safety")


class CleanDecision(NamedTuple):
    """The model's actions on clean observations, and (fixed thresholds only) where the safe set was empty."""

    actions: th.Tensor  # (batch,) long
    empty: th.Tensor | None  # (batch,) bool, or None when the rule cannot leave the safe set empty
    scale: th.Tensor  # (batch,) largest |Q| of any head: the scale of the rounding tolerance


class DecisionBounds:
    """Exact and interval-bounded violations of a model's decision (see the module's docstring).

    :param model: an SB3 ``DQN`` (or subclass, such as ``RobustDQN``) or a ``SafeDQN``, with an MLP
        policy on Box observations.
    :raises ValueError: for a non-Discrete action space, a network these bounds do not cover, or a
        SafeDQN whose threshold is a callable (which cannot be bounded).
    """

    def __init__(self, model: Any) -> None:
        if not isinstance(getattr(model, "action_space", None), spaces.Discrete):
            raise ValueError(
                f"robust training and certification need a Discrete action space (one Q-value per action), "
                f"got {getattr(model, 'action_space', None)}"
            )
        if not hasattr(model, "q_net"):
            raise ValueError(
                f"robust training and certification need a DQN-like model with a q_net, got {type(model).__name__}"
            )
        self.model = model
        self._score_adapter: ScoreAdapter | None = None
        self.network = NetworkBounds(model.q_net)
        self.rule: ThresholdRule | None = model.q_net.threshold if self.network.multi_head else None
        if self.rule is not None and self.rule.kind == "callable":
            raise ValueError(
                f"the safety threshold {self.rule.spec!r} is a callable, which interval bounds cannot bound: robust training "
                "and certification need one of the named rules ('mean', 'median', 'quantile:q', 'margin:tau', "
                "'mean-margin:tau') or a fixed number"
            )

    @property
    def score_adapter(self) -> ScoreAdapter:
        """The attacks' scores of the model (:func:`~sb3_safedqn.attacks.find_adapter`), looked up once."""
        if self._score_adapter is None:
            self._score_adapter = find_adapter(self.model)
        return self._score_adapter

    # ------------------------------------------------------------------ point values
    def _heads(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """Q_total and (SafeDQN) Q_safety at the observations, differentiable."""
        q_net = self.model.q_net
        if not self.network.multi_head:
            return q_net.q_net(q_net.extract_features(obs, q_net.features_extractor)), None
        q, _ = q_net.stacked_q_values(obs)
        return q[GOAL] + q[SAFETY], q[SAFETY]

    def decide(self, obs: th.Tensor) -> CleanDecision:
        """The model's deterministic actions, as its ``predict`` gives them."""
        with th.no_grad():
            q_total, q_safety = self._heads(obs)
            if q_safety is None:
                return CleanDecision(q_total.argmax(dim=-1), None, q_total.abs().amax(dim=-1))
            rule = self.rule
            q_goal = q_total - q_safety
            actions = safe_actions(q_goal, q_safety, rule, q_total)  # type: ignore[arg-type]
            empty = None
            if rule.may_be_empty:  # type: ignore[union-attr]
                empty = (q_safety < rule(q_safety).unsqueeze(-1)).all(dim=-1)  # type: ignore[misc]
            scale = th.maximum(q_goal.abs().amax(dim=-1), q_safety.abs().amax(dim=-1))
            return CleanDecision(actions, empty, scale)

    def violation(self, obs: th.Tensor, clean: CleanDecision, part: str = "decision") -> th.Tensor:
        """R at the observations themselves, (batch,): differentiable in the observations and the weights.

        :param part: ``"decision"`` (R: the action may change) or ``"safety"`` (only condition 1: a* may
            leave the safe set, ``-m_{a*}``; see :func:`check_part`).
        """
        self.check_part(part)
        q_total, q_safety = self._heads(obs)
        chosen = clean.actions.view(-1, 1)
        total_vs_chosen = q_total - q_total.gather(1, chosen)
        if q_safety is None:
            return _violation(total_vs_chosen, None, None, chosen)
        margins = q_safety - self.rule(q_safety).unsqueeze(-1)  # type: ignore[misc]
        violation = _violation(total_vs_chosen, margins, margins, chosen, part)
        if clean.empty is not None and bool(clean.empty.any()):
            fallback = _empty_set_violation(margins, q_safety - q_safety.gather(1, chosen), chosen)
            violation = th.where(clean.empty, fallback, violation)
        return violation

    def check_part(self, part: str) -> None:
        """A ValueError for a ``part`` of the violation this model does not have."""
        if part not in VIOLATION_PARTS:
            raise ValueError(f"the violation's part must be one of {VIOLATION_PARTS}, got {part!r}")
        if part == "safety" and self.rule is None:
            raise ValueError(
                f"the violation's part 'safety' (the chosen action stays safe) needs a safety head (SafeDQN); "
                f"a {type(self.model).__name__} has one Q-function: use part 'decision'"
            )

    @property
    def threshold_offset(self) -> float:
        """The largest |constant| the threshold rule adds (a margin's tau, a fixed threshold), for the rounding bound."""
        rule = self.rule
        if rule is None or rule.kind == "callable":
            return 0.0
        if rule.kind == "fixed":
            return abs(float(rule.parameter))
        margin = rule.margin
        return float(margin) if margin is not None and math.isfinite(margin) else 0.0

    # ------------------------------------------------------------------ bounds over boxes
    def violation_bound(self, box: Interval, clean: CleanDecision, dtype: th.dtype = th.float32, method: str = "ibp",
                        beta: float = 1.0, rounding: bool = False, part: str = "decision") -> th.Tensor:  # fmt: skip
        """An upper bound of R over the boxes of observations, (batch,): differentiable in the weights.

        :param method: ``"ibp"``, ``"crown"`` or ``"crown-ibp"`` (:class:`~sb3_safedqn.robust.NetworkBounds`).
            CROWN bounds only the differences that involve the chosen action (rows and columns of
            a*), which is all R needs, except for the median and quantile rules, whose threshold
            depends on every difference.
        :param beta: CROWN-IBP's mixture with IBP (1: CROWN's bound alone).
        :param rounding: bound the float32 network's hidden layers (:meth:`~sb3_safedqn.robust.NetworkBounds.pair_bounds`);
            the heads' own rounding is then :meth:`~sb3_safedqn.robust.NetworkBounds.decision_error`.
        :param part: as for :meth:`violation`.
        """
        self.check_part(part)
        rule = self.rule
        restrict = rule is None or rule.kind not in ("median", "quantile")
        chosen_actions = clean.actions if method != "ibp" and restrict else None
        fixed = rule is not None and rule.kind == "fixed"
        pairs = self.network.pair_bounds(box.lower, box.upper, dtype, method, chosen_actions, beta, values=fixed,
                                         rounding=rounding)  # fmt: skip
        assert pairs.total is not None
        chosen = clean.actions.view(-1, 1)
        n = pairs.total.upper.shape[-1]
        # Q_total(b) - Q_total(a*), upper bound, for every b: row b, column a* of the pair bounds.
        total_vs_chosen = pairs.total.upper.gather(2, chosen.view(-1, 1, 1).expand(-1, n, 1)).squeeze(2)
        if self.rule is None:
            return _violation(total_vs_chosen, None, None, chosen)
        margins = margin_bounds(self.rule, pairs)
        violation = _violation(total_vs_chosen, margins.lower, margins.upper, chosen, part)
        if clean.empty is not None and bool(clean.empty.any()):
            safety_vs_chosen = pairs.safety.upper.gather(2, chosen.view(-1, 1, 1).expand(-1, n, 1)).squeeze(2)  # type: ignore[union-attr]
            fallback = _empty_set_violation(margins.upper, safety_vs_chosen, chosen)
            violation = th.where(clean.empty, fallback, violation)
        return violation


def _violation(total_vs_chosen: th.Tensor, margin_lower: th.Tensor | None, margin_upper: th.Tensor | None,
               chosen: th.Tensor, part: str = "decision") -> th.Tensor:  # fmt: skip
    """R from its parts: (batch, n) upper bounds of Q_total(b) - Q_total(a*) and the margins' bounds."""
    others = th.ones_like(total_vs_chosen, dtype=th.bool).scatter(1, chosen, False)
    if margin_upper is None:  # every action is eligible: the DQN case
        return total_vs_chosen.masked_fill(~others, -math.inf).amax(dim=1)
    stays_safe = -margin_lower.gather(1, chosen).squeeze(1)  # type: ignore[union-attr]
    if part == "safety":
        return stays_safe
    competing = th.minimum(total_vs_chosen, margin_upper).masked_fill(~others, -math.inf).amax(dim=1)
    return th.maximum(stays_safe, competing)


def _empty_set_violation(margin_upper: th.Tensor, safety_vs_chosen: th.Tensor, chosen: th.Tensor) -> th.Tensor:
    others = th.ones_like(safety_vs_chosen, dtype=th.bool).scatter(1, chosen, False)
    return th.maximum(margin_upper.amax(dim=1), safety_vs_chosen.masked_fill(~others, -math.inf).amax(dim=1))


def margin_bounds(rule: ThresholdRule, pairs: PairBounds) -> Interval:
    """Bounds of every action's margin to the threshold, m_a = Q_safety(a) - delta, (batch, n).

    Each computed threshold is written through the pairwise differences d_aj = Q_safety(a) - Q_safety(j)
    (affine in the safety trunk's last layer, so tightly bounded), in which every rule is monotone:

    * ``mean``: delta = min(mean, max), so m_a = max(Q_a - mean_j Q_j, min_j d_aj);
    * ``median`` and ``quantile:q``: m_a = max(quantile_{1-q}(d_a.), min_j d_aj) (the interpolated
      quantile is monotone in each value and quantile_q(-x) = -quantile_{1-q}(x));
    * ``margin:tau``: m_a = min_j d_aj + tau; ``mean-margin:tau``: m_a = max(Q_a - mean_j Q_j, min_j d_aj + tau);
      before a ``p%`` margin has seen a penalty tau is infinite and every action is safe (m = +inf);
    * a fixed number c: m_a = Q_a - c.
    """
    safety, vs_mean, value = pairs.safety, pairs.safety_vs_mean, pairs.safety_value
    assert safety is not None and vs_mean is not None
    kind = rule.kind
    if kind == "callable":
        raise ValueError(f"the safety threshold {rule.spec!r} is a callable, which interval bounds cannot bound")
    if kind == "fixed":
        assert value is not None, "a fixed threshold's margins need the safety values' bounds"
        return Interval(value.lower - rule.parameter, value.upper - rule.parameter)
    if rule.is_margin and rule.margin == math.inf:
        infinite = th.full_like(vs_mean.lower, math.inf)
        return Interval(infinite, infinite)
    to_max = Interval(safety.lower.amin(dim=2), safety.upper.amin(dim=2))  # Q_a - max_j Q_j
    if kind == "mean":
        return _maximum(vs_mean, to_max)
    if kind in ("median", "quantile"):
        q = 1.0 - (0.5 if kind == "median" else float(rule.parameter))
        to_quantile = Interval(th.quantile(safety.lower, q, dim=2), th.quantile(safety.upper, q, dim=2))
        return _maximum(to_quantile, to_max)
    tau = float(rule.margin)  # type: ignore[arg-type]
    to_margin = Interval(to_max.lower + tau, to_max.upper + tau)
    return to_margin if kind == "margin" else _maximum(vs_mean, to_margin)


def _maximum(first: Interval, second: Interval) -> Interval:
    return Interval(th.maximum(first.lower, second.lower), th.maximum(first.upper, second.upper))
