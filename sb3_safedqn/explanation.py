"""What SafeDQN's two heads say about a state: ``model.explain(obs)`` returns a :class:`SafetyExplanation`."""

from __future__ import annotations

from typing import NamedTuple, cast

import numpy as np
import torch as th

from sb3_safedqn._checks import check_real
from sb3_safedqn.common.safety import SafeDecision
from sb3_safedqn.robust.selection import WorstCaseDecision, WorstCaseSafety


class SafetyExplanation(NamedTuple):
    """One observation's (or a batch's) view through SafeDQN.

    Per-action arrays have shape ``(n_actions,)`` for one observation and ``(batch, n_actions)``
    for a batch; per-observation fields are scalars or ``(batch,)``.

    With the worst-case safety rule (``robust_selection``), ``action`` is that rule's, and the
    fields after ``temperature`` show it: the radius, the bounds of Q_safety and of each action's
    margin to the threshold over the ball, and the worst-case safe set (margin's lower bound >= 0).
    Without it they are None, and ``action`` is the safety rule's.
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
    worst_case_epsilon: float | None = None  # the radius of the worst-case rule
    safety_lower: np.ndarray | None = None  # lower bound of Q_safety over the ball
    safety_upper: np.ndarray | None = None  # upper bound of Q_safety over the ball
    margin_lower: np.ndarray | None = None  # lower bound of Q_safety - threshold over the ball
    worst_case_safe: np.ndarray | None = None  # bool: margin_lower >= 0, safe everywhere in the ball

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
    worst_case: WorstCaseDecision | None = None,
    rule: WorstCaseSafety | None = None,
) -> SafetyExplanation:
    """Assemble a :class:`SafetyExplanation` from one forward pass (and the worst-case rule's decision, if it acts)."""
    temperature = check_real(temperature, "temperature", 0.0, low_open=True, meaning="of the softmax")

    def out(tensor: th.Tensor) -> np.ndarray:
        array = tensor.detach().cpu().numpy()
        return array if batched else array[0]

    def scalar(tensor: th.Tensor) -> np.ndarray | float | int:
        array = out(tensor)
        return array.item() if not batched else array

    def index(tensor: th.Tensor) -> np.ndarray | int:
        return cast("np.ndarray | int", scalar(tensor))  # an integer tensor's item() is an int

    return SafetyExplanation(
        q_goal=out(q_goal),
        q_safety=out(q_safety),
        q_total=out(decision.q_total),
        goal_value=scalar(goal_value),
        safety_value=scalar(safety_value),
        threshold=scalar(decision.threshold),
        safe_actions=out(decision.safe_mask),
        action=index(decision.actions if worst_case is None else worst_case.actions),
        goal_action=index(q_goal.argmax(dim=-1)),
        safety_action=index(q_safety.argmax(dim=-1)),
        total_probabilities=out(th.softmax(decision.q_total / temperature, dim=-1)),
        goal_probabilities=out(th.softmax(q_goal / temperature, dim=-1)),
        safety_probabilities=out(th.softmax(q_safety / temperature, dim=-1)),
        temperature=float(temperature),
        worst_case_epsilon=None if worst_case is None or rule is None else float(rule.epsilon),
        safety_lower=None if worst_case is None else out(worst_case.safety_lower),
        safety_upper=None if worst_case is None else out(worst_case.safety_upper),
        margin_lower=None if worst_case is None else out(worst_case.margin_lower),
        worst_case_safe=None if worst_case is None else out(worst_case.safe),
    )
