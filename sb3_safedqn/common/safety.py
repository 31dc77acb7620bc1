"""The safety-threshold rule and the reward-split protocol.

The rule (DESIGN.md, "SafeDQN: the paper's rule, made precise"): with a threshold delta(x), the safe
set is S = {u : Q_safety(x, u) >= delta(x)} and the action is argmax over S of Q_goal + Q_safety.
When S is empty, which only a fixed threshold can cause, the action is argmax Q_safety.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch as th

#: What ``safety_threshold`` accepts: ``"mean"``, ``"median"``, ``"quantile:q"`` (q in [0, 1]), a number,
#: or a callable mapping the (batch, n_actions) safety Q-values to one threshold per observation.
ThresholdSpec = str | float | Callable[[th.Tensor], th.Tensor]


class SafeDecision(NamedTuple):
    """The outcome of the safety-threshold rule for a batch of observations."""

    actions: th.Tensor  # (batch,) long
    q_total: th.Tensor  # (batch, n_actions)
    threshold: th.Tensor  # (batch,)
    safe_mask: th.Tensor  # (batch, n_actions) bool: Q_safety >= threshold
    overridden: th.Tensor  # (batch,) bool: the rule changed the action from argmax Q_total


class ThresholdRule:
    """A validated ``safety_threshold``: call it on safety Q-values of shape (batch, n_actions) to get (batch,).

    :param spec: see :data:`ThresholdSpec`.
    :raises ValueError: for an unknown string, a quantile outside [0, 1], or a non-finite number.
    """

    def __init__(self, spec: ThresholdSpec) -> None:
        self.spec = spec
        self._fn: Callable[[th.Tensor], th.Tensor]
        if isinstance(spec, bool):
            raise ValueError(f"safety_threshold must be 'mean', 'median', 'quantile:q', a number or a callable; got {spec!r}")
        if isinstance(spec, str):
            if spec == "mean":
                self._fn = _mean
            elif spec == "median":
                self._fn = _median
            elif spec.startswith("quantile:"):
                try:
                    q = float(spec.split(":", 1)[1])
                except ValueError:
                    q = math.nan
                if not 0.0 <= q <= 1.0:
                    raise ValueError(f"safety_threshold 'quantile:q' needs q in [0, 1], got {spec!r}")
                self._fn = lambda values: th.quantile(values, q, dim=-1)
            else:
                raise ValueError(
                    f"unknown safety_threshold {spec!r}; expected 'mean', 'median', 'quantile:q' (q in [0, 1]), "
                    "a number or a callable"
                )
        elif isinstance(spec, numbers.Real):
            value = float(spec)
            if not math.isfinite(value):
                raise ValueError(f"a numeric safety_threshold must be finite, got {spec!r}")
            self._fn = lambda values: values.new_full(values.shape[:-1], value)
        elif callable(spec):
            self._fn = self._checked(spec)
        else:
            raise ValueError(
                f"safety_threshold must be 'mean', 'median', 'quantile:q', a number or a callable; got {type(spec).__name__}"
            )

    @staticmethod
    def _checked(fn: Callable[[th.Tensor], Any]) -> Callable[[th.Tensor], th.Tensor]:
        def wrapped(values: th.Tensor) -> th.Tensor:
            out = th.as_tensor(fn(values), dtype=values.dtype, device=values.device)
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

        return wrapped

    def __call__(self, q_safety: th.Tensor) -> th.Tensor:
        return self._fn(q_safety)

    def __repr__(self) -> str:
        return f"ThresholdRule({self.spec!r})"


def _mean(values: th.Tensor) -> th.Tensor:
    return values.mean(dim=-1)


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
    actions = _best_safe(q_total, q_safety, unsafe)
    return SafeDecision(actions, q_total, delta, ~unsafe, actions != q_total.argmax(dim=-1))


def safe_actions(q_goal: th.Tensor, q_safety: th.Tensor, threshold: ThresholdRule) -> th.Tensor:
    """The actions of :func:`safe_greedy` alone, with fewer tensor operations (for the TD targets)."""
    return _best_safe(q_goal + q_safety, q_safety, q_safety < threshold(q_safety).unsqueeze(-1))


def _best_safe(q_total: th.Tensor, q_safety: th.Tensor, unsafe: th.Tensor) -> th.Tensor:
    actions = q_total.masked_fill(unsafe, -math.inf).argmax(dim=-1)
    empty = unsafe.all(dim=-1)
    if bool(empty.any()):  # only a fixed threshold can leave no action safe: take the safest
        actions = th.where(empty, q_safety.argmax(dim=-1), actions)
    return actions


# ----------------------------------------------------------------------------- the reward-split protocol
class SafetyRewardError(ValueError):
    """An env step whose ``info`` does not report a usable safety reward."""


def extract_safety_rewards(infos: Sequence[dict[str, Any]], key: str, n_envs: int) -> np.ndarray:
    """Read ``info[key]`` for every env of one step.

    :raises SafetyRewardError: when the key is missing, or the value is not a finite real number;
        the message names the key, the env index and the keys that are present.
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
        values[i] = value
    return values
