"""The adaptive attack on a decision: PGD on the decision's own violation R, not on a head's cross-entropy.

FGSM and PGD (:mod:`sb3_safedqn.attacks`) push one head's scores away from the model's action. A
SafeDQN's action is the threshold rule's, a function of both heads; an attack on one head's
cross-entropy is not aimed at what decides. :class:`ViolationPGD` ascends the violation that robust
training pushes down and ``certify`` bounds (:mod:`sb3_safedqn.robust.decision`): the largest of
"the chosen action leaves the safe set" and "another action becomes safe and better in total
value". It is SA-PGD's inner maximisation used as an attack, as the field's adaptive attacks on
certified defences do: the defender's own objective is the attacker's loss.
"""

from __future__ import annotations

from typing import Any

import torch as th

from sb3_safedqn.attacks.perturbations import PGD, ScoresOf
from sb3_safedqn.robust.decision import VIOLATION_PARTS, CleanDecision, DecisionBounds
from sb3_safedqn.robust.regularizers import violation_pgd


class ViolationPGD(PGD):
    """PGD that ascends the decision's violation R (or its ``part``) around the model's action.

    Use it as any perturbation: ``VecAttack(venv, model, ViolationPGD(0.01, steps=20, restarts=3))``;
    ``VecAttack`` binds it to ``model``. Its "clean action" is the model's own (under the worst-case
    safety rule, that rule's action); the violation is the plain rule's at the perturbed observation.
    Against the worst-case rule this is an approximation of an attack on the rule itself, which
    would ascend through the rule's bounds (one CROWN pass per PGD step and decision).
    ``target`` and ``label`` of ``VecAttack`` do not change the loss (they still set the timing's preferences).

    :param epsilon: the l-inf budget.
    :param steps: PGD steps (step size 2.5 * epsilon / steps, from a uniform random start).
    :param restarts: random starts; the end point with the largest violation is kept.
    :param part: ``"decision"`` (R) or ``"safety"`` (only -m_{a*}: push the chosen action out of the safe set).
    """

    def __init__(self, epsilon: float, steps: int = 20, restarts: int = 1, part: str = "decision") -> None:
        super().__init__(epsilon, steps=steps, restarts=restarts)
        if part not in VIOLATION_PARTS:
            raise ValueError(f"part must be one of {VIOLATION_PARTS}, got {part!r}")
        self.part = part
        self._decision: DecisionBounds | None = None

    def bind(self, model: Any) -> None:
        self._decision = DecisionBounds(model)
        self._decision.check_part(self.part)

    def perturb(
        self,
        scores_of: ScoresOf,
        clean: th.Tensor,
        labels: th.Tensor,
        low: th.Tensor,
        high: th.Tensor,
        generator: th.Generator,
    ) -> th.Tensor:
        if self._decision is None:
            raise RuntimeError(
                "ViolationPGD needs its model: wrap the env in VecAttack(venv, model, ViolationPGD(...)), which binds it"
            )
        if self.epsilon == 0:
            return clean
        with th.no_grad():
            plain = self._decision.decide(clean)
        chosen = CleanDecision(labels.to(plain.actions.device), plain.empty, plain.scale)
        return violation_pgd(self._decision, clean, chosen, self.epsilon, low, high, self.steps, self.restarts,
                             generator, self.part)  # fmt: skip

    def __repr__(self) -> str:
        return f"ViolationPGD(epsilon={self.epsilon}, steps={self.steps}, restarts={self.restarts}, part={self.part!r})"
