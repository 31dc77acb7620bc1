"""What SafeDQN's two heads say about a state: ``model.explain(obs)`` returns a :class:`SafetyExplanation`."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch as th

from sb3_safedqn._checks import check_real
from sb3_safedqn.common.safety import SafeDecision


class SafetyExplanation(NamedTuple):
    """One observation's (or a batch's) view through SafeDQN.

    Per-action arrays have shape ``(n_actions,)`` for one observation and ``(batch, n_actions)``
    for a batch; per-observation fields are scalars or ``(batch,)``.
    """

    q_goal: np.ndarray
    q_safety: np.ndarray
    q_total: np.ndarray  # q_goal + q_safety
    goal_value: np.ndarray | float  # V of the goal dueling head
    safety_value: np.ndarray | float  # V of the safety dueling head: the state's safety awareness
    threshold: np.ndarray | float  # delta(x) of the safety rule
    safe_actions: np.ndarray  # bool: q_safety >= threshold
    action: np.ndarray | int  # argmax of q_total over the safe actions (argmax q_safety if none is safe)
    goal_action: np.ndarray | int  # argmax q_goal
    safety_action: np.ndarray | int  # argmax q_safety
    total_probabilities: np.ndarray  # softmax(q_total / temperature): the heat maps of the paper
    goal_probabilities: np.ndarray
    safety_probabilities: np.ndarray
    temperature: float

    @property
    def overridden(self) -> np.ndarray | bool:
        """Whether the safety rule changed the action away from argmax q_total."""
        return self.action != np.argmax(self.q_total, axis=-1)


def build_explanation(
    q_goal: th.Tensor,
    q_safety: th.Tensor,
    goal_value: th.Tensor,
    safety_value: th.Tensor,
    decision: SafeDecision,
    temperature: float,
    batched: bool,
) -> SafetyExplanation:
    """Assemble a :class:`SafetyExplanation` from one forward pass."""
    temperature = check_real(temperature, "temperature", 0.0, low_open=True, meaning="of the softmax")

    def out(tensor: th.Tensor) -> np.ndarray:
        array = tensor.detach().cpu().numpy()
        return array if batched else array[0]

    def scalar(tensor: th.Tensor) -> np.ndarray | float | int:
        array = out(tensor)
        return array.item() if not batched else array

    return SafetyExplanation(
        q_goal=out(q_goal),
        q_safety=out(q_safety),
        q_total=out(decision.q_total),
        goal_value=scalar(goal_value),
        safety_value=scalar(safety_value),
        threshold=scalar(decision.threshold),
        safe_actions=out(decision.safe_mask),
        action=scalar(decision.actions),
        goal_action=scalar(q_goal.argmax(dim=-1)),
        safety_action=scalar(q_safety.argmax(dim=-1)),
        total_probabilities=out(th.softmax(decision.q_total / temperature, dim=-1)),
        goal_probabilities=out(th.softmax(q_goal / temperature, dim=-1)),
        safety_probabilities=out(th.softmax(q_safety / temperature, dim=-1)),
        temperature=float(temperature),
    )
