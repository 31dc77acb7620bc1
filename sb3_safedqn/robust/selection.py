"""The worst-case safety rule: SafeDQN acts on the lower bound of its safety head over the epsilon-ball.

SafeDQN's rule takes the best total value among the actions whose safety value clears the
threshold, S(x) = {a : m_a(x) >= 0} with the margin m_a = Q_safety(x, a) - delta(x). An attacker
who moves the observation within the l-inf ball of radius epsilon can move the margins and so the
safe set. The worst-case rule (:class:`WorstCaseSafety`) decides at the observation it is shown,
x', with the ball B(x') around it, which holds the true observation x whenever the attack is
within epsilon:

* an action is *worst-case safe* when a sound lower bound of its margin over B(x') is >= 0:
  ``L_a = lower bound of min_{z in B(x')} m_a(z)``, with the threshold bounded together with the
  safety value (through :func:`~sb3_safedqn.robust.margin_bounds`: for the mean rule
  ``m_a = max(Q_a - mean_j Q_j, min_j (Q_a - Q_j))``, for the median and quantile rules
  ``max(quantile_{1-q}(Q_a - Q_.), min_j (Q_a - Q_j))``, for ``margin:tau`` ``min_j (Q_a - Q_j) + tau``,
  for a fixed c ``Q_a - c``), minus the float32 rounding slack;
* among the worst-case safe actions it takes the one with the best total value at x';
* if none is, the one with the largest lower bound of Q_safety over B(x').

So a worst-case safe action is in S(z) for every z in B(x'), x included: whatever the attack
within epsilon, the action taken is one the model's own safety head counts as safe at the true
observation (docs/robustness.md derives this, and what it does not cover: the goal head's choice
among the safe actions can still be steered).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch as th

from sb3_safedqn._checks import check_real, is_real
from sb3_safedqn.common.safety import ThresholdRule
from sb3_safedqn.robust.bounds import Interval, NetworkBounds
from sb3_safedqn.robust.crown import check_method
from sb3_safedqn.robust.decision import margin_bounds

#: Relative widening of the ball: the attacked observation x' = x + delta is rounded to float32, so
#: the true x lies within epsilon (1 + u) + u |x'| of it (u: float32's unit roundoff).
WIDEN = 1e-6


class WorstCaseDecision(NamedTuple):
    """The worst-case rule's outcome for a batch (n = number of actions)."""

    actions: th.Tensor  # (batch,) long
    margin_lower: th.Tensor  # (batch, n): lower bound of each action's margin to the threshold over the ball
    safety_lower: th.Tensor  # (batch, n): lower bound of Q_safety over the ball
    safety_upper: th.Tensor  # (batch, n): upper bound of Q_safety over the ball
    safe: th.Tensor  # (batch, n) bool: worst-case safe (margin_lower >= 0)
    empty: th.Tensor  # (batch,) bool: no action is worst-case safe (the action is argmax safety_lower)


class WorstCaseSafety:
    """SafeDQN's worst-case safety rule at act time (``SafeDQN(..., robust_selection=...)``; module docstring).

    The ball is the full l-inf ball of radius ``epsilon`` around the observation the model is
    shown, in the units the model sees (after ``VecNormalize``: normalised units), and it is not
    clipped to the observation bounds: it contains every point an attack within epsilon can
    reach, whatever wrappers clip, so the rule needs no env and is sound under any of them.

    :param epsilon: the l-inf radius, >= 0 (0: the plain rule, up to the rounding slack).
    :param method: ``"crown"`` (default: backward linear relaxations, tight enough for naturally
        trained networks, about 10x a plain decision for one observation), or ``"ibp"`` (interval
        bounds, about 2.3x: on a naturally trained network they are often too loose to keep any
        action worst-case safe, so the rule falls back everywhere; fit for networks trained with
        interval bounds); ``"crown-ibp"`` is accepted too. docs/robustness.md has the measurements.
    """

    def __init__(self, epsilon: float, method: str = "crown") -> None:
        self.epsilon = check_real(epsilon, "epsilon", low=0.0, meaning="the l-inf radius of the worst-case rule")
        self.method = check_method(method)
        self._bounds: NetworkBounds | None = None

    def bounds(self, q_net: Any) -> NetworkBounds:
        """The network's bounds (built once per network, and checked: ValueError for a network they do not cover)."""
        if self._bounds is None or self._bounds.q_net is not q_net:
            self._bounds = NetworkBounds(q_net)
        return self._bounds

    def check(self, q_net: Any, rule: ThresholdRule) -> None:
        """A ValueError if this rule cannot act for ``q_net`` with ``rule`` (a callable threshold, a CNN...)."""
        if rule.kind == "callable":
            raise ValueError(
                f"the worst-case safety rule bounds the threshold, and the threshold {rule.spec!r} is a callable, which "
                "cannot be bounded: use a named rule ('mean', 'median', 'quantile:q', 'margin:tau', 'mean-margin:tau') "
                "or a number"
            )
        self.bounds(q_net)

    def decide(self, q_net: Any, observations: th.Tensor, q_goal: th.Tensor, q_safety: th.Tensor) -> WorstCaseDecision:
        """The rule on a batch of preprocessed observations, given the heads' Q-values there (no gradients)."""
        rule: ThresholdRule = q_net.threshold
        if rule.kind == "callable":
            self.check(q_net, rule)
        bounds = self.bounds(q_net)
        with th.no_grad():
            x = observations.flatten(1).float()
            radius = self.epsilon + WIDEN * (1 + float(x.abs().amax()))  # the ball is not clipped: see the class docstring
            box = Interval(x - radius, x + radius)
            offset = abs(float(rule.parameter)) if rule.kind == "fixed" else (rule.margin or 0.0)
            offset = offset if math.isfinite(offset) else 0.0
            # The float32 network decides at the true x; its values there are within the rounding slack of the bounds.
            pairs, slack = bounds.safety_bounds(box.lower, box.upper, self.method, offset)
            assert pairs.safety_value is not None
            margins = margin_bounds(rule, pairs)
            margin_lower = margins.lower - slack
            safety_lower, safety_upper = pairs.safety_value.lower - slack, pairs.safety_value.upper + slack
            unsafe = margin_lower < 0
            empty = unsafe.all(dim=1)
            actions = (q_goal + q_safety).masked_fill(unsafe, -math.inf).argmax(dim=1)
            if bool(empty.any()):
                actions = th.where(empty, safety_lower.argmax(dim=1), actions)
        return WorstCaseDecision(actions, margin_lower, safety_lower, safety_upper, ~unsafe, empty)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_bounds": None}  # the bounds hold the network: rebuilt where the rule is used

    def __repr__(self) -> str:
        return f"WorstCaseSafety(epsilon={self.epsilon}, method={self.method!r})"

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and repr(other) == repr(self)

    def __hash__(self) -> int:
        return hash(repr(self))


def check_robust_selection(value: Any) -> WorstCaseSafety | None:
    """``robust_selection`` as a rule: None, a radius (CROWN bounds), or a :class:`WorstCaseSafety`; else a TypeError."""
    if value is None or isinstance(value, WorstCaseSafety):
        return value
    if is_real(value):
        return WorstCaseSafety(float(value))
    raise TypeError(
        f"robust_selection must be None, an l-inf radius (a number >= 0, bounded with CROWN) or an "
        f"sb3_safedqn.robust.WorstCaseSafety(epsilon, method), got {value!r}"
    )
