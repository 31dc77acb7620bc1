"""The safety-threshold rule and the reward-split protocol.

The rule (the paper's, made precise): with a threshold delta(x), the safe
set is S = {u : Q_safety(x, u) >= delta(x)} and the action is argmax over S of Q_goal + Q_safety.

A computed threshold (every string rule) never exceeds max_u Q_safety(x, u), so its safe set always
holds the safest action. Only a fixed number or a callable can leave S empty; the action is then
argmax Q_safety.

The margin rules know indifference: they keep every action whose safety value is within a margin
tau of the best, so a safety head whose values differ only by noise excludes nothing. tau is either
absolute (``"margin:0.05"``) or a fraction of the largest safety penalty seen in training
(``"margin:5%"``); see docs/safedqn.md for the design.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, cast

import numpy as np
import torch as th

#: What ``safety_threshold`` accepts: ``"mean"``, ``"median"``, ``"quantile:q"`` (q in [0, 1]),
#: ``"margin:tau"``, ``"mean-margin:tau"`` (tau >= 0, absolute or ``"p%"`` of the largest safety penalty
#: seen), a number, or a callable mapping the (batch, n_actions) safety Q-values to one threshold per observation.
ThresholdSpec = str | float | Callable[[th.Tensor], th.Tensor]

#: The default rule of :class:`~sb3_safedqn.SafeDQN` (chosen from the measurements in docs/safedqn.md).
DEFAULT_THRESHOLD = "mean-margin:5%"
#: The heads' order where SafeDQN stacks its Q-values (``stacked_q_values``): goal, then safety.
GOAL, SAFETY = 0, 1

#: The largest magnitude float32 (the replay buffers' dtype) holds; rewards beyond it would be stored as inf.
FLOAT32_MAX = float(np.finfo(np.float32).max)

_EXPECTED = (
    "expected 'mean', 'median', 'quantile:q' (q in [0, 1]), 'margin:tau' or 'mean-margin:tau' (tau >= 0, "
    "or 'p%' of the largest safety penalty seen), a number or a callable"
)


class SafeDecision(NamedTuple):
    """The outcome of the safety-threshold rule for a batch of observations."""

    actions: th.Tensor  # (batch,) long
    q_total: th.Tensor  # (batch, n_actions)
    threshold: th.Tensor  # (batch,)
    safe_mask: th.Tensor  # (batch, n_actions) bool: Q_safety >= threshold
    overridden: th.Tensor  # (batch,) bool: the rule changed the action from argmax Q_total


class ThresholdRule:
    """A validated ``safety_threshold``: call it on safety Q-values of shape (batch, n_actions) to get (batch,).

    One rule object is shared by a SafeDQN policy's online and target networks; :meth:`set`
    changes it in place, so both follow.

    :param spec: see :data:`ThresholdSpec`.
    :raises ValueError: for an unknown string, a quantile outside [0, 1], a negative or non-finite
        margin, or a non-finite number.
    """

    def __init__(self, spec: ThresholdSpec) -> None:
        #: The largest safety penalty (-min safety reward) seen in training; 0 until one is seen.
        #: Only the ``p%`` margins read it (the policy keeps it, and saves it with the weights).
        self.penalty_scale = 0.0
        #: The factor from the env's safety-reward units to those the safety head learns: 1, or
        #: ``VecNormalize``'s reward scale 1 / sqrt(var + epsilon) when it normalises rewards. Margins are
        #: given in the env's units and applied in the head's.
        self.reward_scale = 1.0
        self.set(spec)

    def set(self, spec: ThresholdSpec) -> None:
        """Replace the rule (validated first: on error the rule is unchanged)."""
        kind, parameter, relative = _parse(spec)
        self.spec, self._kind, self._parameter, self.relative = spec, kind, parameter, relative
        #: Whether the safe set can be empty (a fixed number or a callable); the action is then argmax Q_safety.
        self.may_be_empty = kind in ("fixed", "callable")
        #: A margin rule ("margin:tau" or "mean-margin:tau"), which knows indifference.
        self.is_margin = kind in ("margin", "mean-margin")

    @property
    def kind(self) -> str:
        """The rule's kind: "mean", "median", "quantile", "margin", "mean-margin", "fixed" or "callable"."""
        return self._kind

    @property
    def parameter(self) -> Any:
        """The rule's parameter: q of a quantile, the number of a fixed rule, the callable (None otherwise)."""
        return self._parameter

    @property
    def margin(self) -> float | None:
        """tau of a margin rule in the units the safety head learns (the env's safety-reward units times
        :attr:`reward_scale`); inf for a ``p%`` margin before any penalty."""
        if self._kind not in ("margin", "mean-margin"):
            return None
        if not self.relative:
            return self._parameter * self.reward_scale
        if self.penalty_scale <= 0:
            return math.inf
        return self._parameter * self.penalty_scale * self.reward_scale

    def __call__(self, q_safety: th.Tensor) -> th.Tensor:
        """The threshold delta(x), shape (batch,)."""
        kind = self._kind
        if kind == "mean":
            return th.minimum(q_safety.mean(dim=-1), q_safety.amax(dim=-1))
        if kind in ("margin", "mean-margin"):
            tau = self.margin
            assert tau is not None  # a margin rule has a margin
            if tau == math.inf:  # no penalty seen yet: no evidence that any action is less safe
                return q_safety.new_full(q_safety.shape[:-1], -math.inf)
            delta = q_safety.amax(dim=-1) - tau
            return th.minimum(q_safety.mean(dim=-1), delta) if kind == "mean-margin" else delta
        if kind == "median":
            return th.minimum(_median(q_safety), q_safety.amax(dim=-1))
        if kind == "quantile":
            return th.minimum(th.quantile(q_safety, self._parameter, dim=-1), q_safety.amax(dim=-1))
        if kind == "fixed":
            return q_safety.new_full(q_safety.shape[:-1], self._parameter)
        return _call_checked(self._parameter, q_safety)

    def unsafe(self, q_safety: th.Tensor) -> th.Tensor | None:
        """The (batch, n_actions) mask of the actions below the threshold, or None when every action is safe."""
        if self._kind in ("margin", "mean-margin") and self.margin == math.inf:
            return None
        return q_safety < self(q_safety).unsqueeze(-1)

    def __repr__(self) -> str:
        return f"ThresholdRule({self.spec!r})"


def _parse(spec: ThresholdSpec) -> tuple[str, Any, bool]:
    """(kind, parameter, relative) of a spec, or a ValueError naming what is wrong."""
    if isinstance(spec, bool):
        raise ValueError(f"safety_threshold must be a rule name, a number or a callable; got {spec!r}; {_EXPECTED}")
    if isinstance(spec, str):
        if spec in ("mean", "median"):
            return spec, None, False
        name, _, argument = spec.partition(":")
        if name == "quantile":
            q = _number(argument)
            if not 0.0 <= q <= 1.0:
                raise ValueError(f"safety_threshold 'quantile:q' needs q in [0, 1], got {spec!r}")
            return "quantile", q, False
        if name in ("margin", "mean-margin"):
            relative = argument.endswith("%")
            tau = _number(argument[:-1] if relative else argument)
            if not (math.isfinite(tau) and tau >= 0):
                raise ValueError(
                    f"safety_threshold {name!r} needs a finite margin >= 0 (a number, or 'p%' of the largest safety "
                    f"penalty seen), got {spec!r}"
                )
            return name, tau / 100 if relative else tau, relative
        raise ValueError(f"unknown safety_threshold {spec!r}; {_EXPECTED}")
    if isinstance(spec, numbers.Real):
        if not math.isfinite(float(spec)):
            raise ValueError(f"a numeric safety_threshold must be finite, got {spec!r}")
        return "fixed", float(spec), False
    if callable(spec):
        return "callable", spec, False
    raise ValueError(f"safety_threshold must be a rule name, a number or a callable; got {type(spec).__name__}; {_EXPECTED}")


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def _call_checked(fn: Callable[[th.Tensor], Any], values: th.Tensor) -> th.Tensor:
    out = fn(values)
    if isinstance(out, th.Tensor):
        numeric = not (out.dtype == th.bool or out.dtype.is_complex)
    elif isinstance(out, np.ndarray | np.generic):
        numeric = out.dtype.kind in "fiu"
    else:
        numeric = isinstance(out, numbers.Real) and not isinstance(out, bool)
    if not numeric:
        raise TypeError(
            "a callable safety_threshold must return a real number or a tensor (or array) of one real threshold per "
            f"observation, got {type(out).__name__}" + (f" of dtype {out.dtype}" if hasattr(out, "dtype") else "")
        )
    out = th.as_tensor(out, dtype=values.dtype, device=values.device)
    batch = values.shape[:-1]
    if out.ndim == 0:
        out = out.expand(batch)
    elif out.shape == (*batch, 1):
        out = out.squeeze(-1)
    if out.shape != batch:
        raise ValueError(
            f"a callable safety_threshold must return a scalar or one value per observation (shape {tuple(batch)}), "
            f"got shape {tuple(out.shape)}"
        )
    if not th.isfinite(out).all():
        raise ValueError("a callable safety_threshold returned a non-finite threshold")
    return out


def _median(values: th.Tensor) -> th.Tensor:
    # The interpolated median (th.median would return the lower middle value for an even count).
    ordered = values.sort(dim=-1).values
    n = values.shape[-1]
    return 0.5 * (ordered[..., (n - 1) // 2] + ordered[..., n // 2])


def safe_greedy(q_goal: th.Tensor, q_safety: th.Tensor, threshold: ThresholdRule) -> SafeDecision:
    """Apply the safety-threshold rule to a batch of per-head Q-values of shape (batch, n_actions)."""
    q_total = q_goal + q_safety
    delta = threshold(q_safety)
    unsafe = q_safety < delta.unsqueeze(-1)
    actions = _best_safe(q_total, q_safety, unsafe, threshold.may_be_empty)
    return SafeDecision(actions, q_total, delta, ~unsafe, actions != q_total.argmax(dim=-1))


def safe_actions(
    q_goal: th.Tensor, q_safety: th.Tensor, threshold: ThresholdRule, q_total: th.Tensor | None = None
) -> th.Tensor:
    """The actions of :func:`safe_greedy` alone, with fewer tensor operations (acting and the TD targets).

    :param q_total: ``q_goal + q_safety`` when the caller has it already.
    """
    if q_total is None:
        q_total = q_goal + q_safety
    unsafe = threshold.unsafe(q_safety)
    if unsafe is None:
        return q_total.argmax(dim=-1)
    return _best_safe(q_total, q_safety, unsafe, threshold.may_be_empty)


def _best_safe(q_total: th.Tensor, q_safety: th.Tensor, unsafe: th.Tensor, may_be_empty: bool) -> th.Tensor:
    actions = q_total.masked_fill(unsafe, -math.inf).argmax(dim=-1)
    if may_be_empty:  # a fixed or callable threshold can leave no action safe: take the safest
        empty = unsafe.all(dim=-1)
        if bool(empty.any()):
            actions = th.where(empty, q_safety.argmax(dim=-1), actions)
    return actions


# ----------------------------------------------------------------------------- the reward-split protocol
class SafetyRewardError(ValueError):
    """An env step whose ``info`` does not report a usable safety reward."""


def extract_safety_rewards(infos: Sequence[dict[str, Any]], key: str, n_envs: int) -> np.ndarray:
    """Read ``info[key]`` for every env of one step.

    :raises SafetyRewardError: when the key is missing, or the value is not a real number in
        [-FLOAT32_MAX, 0] (the safety part is a penalty, and the buffers store float32); the
        message names the key, the env index and the keys that are present.
    """
    if len(infos) != n_envs:
        raise SafetyRewardError(f"expected one info dict per env ({n_envs}), got {len(infos)}")
    values = np.empty(n_envs, dtype=np.float32)
    for i, info in enumerate(infos):
        if key not in info:
            raise SafetyRewardError(
                f"info of env {i} has no safety reward under {key!r}; keys present: {sorted(info)}. "
                f"SafeDQN needs envs that report the safety part of the reward in info[{key!r}] "
                "(see sb3_safedqn.wrappers for adapters), or a matching safety_key."
            )
        value = info[key]
        if isinstance(value, np.ndarray) and value.size == 1:
            value = value.reshape(()).item()
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
            raise SafetyRewardError(
                f"info[{key!r}] of env {i} must be a finite real number, got {value!r}; keys present: {sorted(info)}"
            )
        value = cast(float, value)  # a numbers.Real, which compares as a float does
        if value > 0:
            raise SafetyRewardError(
                f"info[{key!r}] of env {i} is {value!r}, but the safety part of the reward must be <= 0 (a penalty). "
                "If the env reports a cost >= 0, wrap it in sb3_safedqn.wrappers.CostToSafetyReward."
            )
        if value < -FLOAT32_MAX:
            raise SafetyRewardError(
                f"info[{key!r}] of env {i} is {value!r}, beyond float32's finite range (+-{FLOAT32_MAX:.4g}) in which "
                "the replay buffer stores it; rescale the reward"
            )
        values[i] = value
    return values


def check_stored_rewards(rewards: np.ndarray, safety_rewards: np.ndarray) -> None:
    """Refuse total rewards, or goal parts (total - safety), that float32 would store as inf or NaN.

    :raises ValueError: naming the env and the value.
    """
    # A loop over Python floats: for the few envs of a step it is several times cheaper than numpy's reductions.
    for i, (value, safety) in enumerate(zip(np.asarray(rewards).tolist(), safety_rewards.tolist(), strict=True)):
        if not abs(value) <= FLOAT32_MAX:  # also NaN
            raise ValueError(
                f"the reward of env {i} is {value!r}; the replay buffer stores rewards as float32 and needs finite "
                f"values within +-{FLOAT32_MAX:.4g}"
            )
        if not abs(value - safety) <= FLOAT32_MAX:
            raise ValueError(
                f"the goal part of the reward of env {i} (reward {value!r} - safety part {safety!r}) is beyond "
                f"float32's finite range (+-{FLOAT32_MAX:.4g}); rescale the reward"
            )
