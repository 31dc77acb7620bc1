"""Adversarial training (Pattanaik et al., 2018): the TD loss learns from perturbed observations."""

from __future__ import annotations

import copy
from typing import Any

import torch as th

from sb3_safedqn._checks import check_real
from sb3_safedqn.attacks.perturbations import PGD, Perturbation
from sb3_safedqn.robust.decision import DecisionBounds
from sb3_safedqn.robust.regularizers import EpsilonSchedule, RobustBatch, RobustTraining


class AdversarialTraining(RobustTraining):
    """Train on adversarial observations made by :mod:`sb3_safedqn.attacks`' perturbations.

    In each gradient step, each replay observation x is replaced, with probability ``probability``,
    by the perturbation's attack on the current online network (aimed at ``target``, pushing away
    from the model's own action at x), and the TD loss is computed at the perturbed observations
    with the clean targets (the next observations are left clean). This is Pattanaik et al.'s
    training on perturbed observations, applied to the sampled batch rather than to the rollout:
    the replay buffer keeps the clean observations, every replay of a transition meets a fresh
    attack on the current network, and the rollout (exploration, episode statistics) is unchanged.

    :param perturbation: an :class:`~sb3_safedqn.attacks.FGSM` or :class:`~sb3_safedqn.attacks.PGD`
        (its epsilon is the budget; default ``PGD(0.03, steps=10)``).
    :param probability: the perturbed share of each batch, in [0, 1]: each sample is perturbed with
        this probability, the rest stay clean (0.5: SA-DQN's ``adv_ratio``, which it applies to the
        rollout's frames rather than to the replayed batch).
    :param target: the scores the attack aims at: ``"total"``, or ``"goal"`` / ``"safety"`` for SafeDQN.
    :param epsilon_schedule: see :class:`~sb3_safedqn.robust.RobustTraining` (default: the full
        epsilon from the start, as Pattanaik et al.; ``(start, end)`` gives SA-DQN's warm-up and
        ramp); the perturbation's epsilon and step size are scaled by it.
    :param epsilon_ramp: the ramp's shape, ``"linear"`` or SA-DQN's ``"smoothed"``.
    """

    def __init__(
        self,
        perturbation: Perturbation | None = None,
        probability: float = 0.5,
        target: str = "total",
        epsilon_schedule: EpsilonSchedule = None,
        epsilon_ramp: str = "linear",
    ) -> None:
        perturbation = PGD(0.03, steps=10) if perturbation is None else perturbation
        if not isinstance(perturbation, Perturbation):
            raise TypeError(f"perturbation must be an FGSM or PGD instance (sb3_safedqn.attacks), got {perturbation!r}")
        super().__init__(perturbation.epsilon, epsilon_schedule, epsilon_ramp)
        self.perturbation = perturbation
        self.probability = check_real(probability, "probability", 0.0, 1.0)
        if not isinstance(target, str):
            raise ValueError(f"target must be a head name such as 'total', got {target!r}")
        self.target = target

    def _fields(self) -> str:
        return (f"perturbation={self.perturbation!r}, probability={self.probability}, target={self.target!r}, "
                f"epsilon_schedule={self.epsilon_schedule}{self._ramp_field()}")  # fmt: skip

    def setup(self, model: Any) -> DecisionBounds:
        decision = super().setup(model)
        targets = decision.score_adapter.targets
        if self.target not in targets:
            raise ValueError(
                f"target {self.target!r} is not available for {type(model).__name__}; its targets: {list(targets)}"
            )
        return decision

    def batch(self, decision: DecisionBounds, observations: th.Tensor, epsilon: float, low: th.Tensor,
              high: th.Tensor) -> RobustBatch:  # fmt: skip
        clean = decision.decide(observations)
        if epsilon <= 0 or self.probability == 0:
            return RobustBatch(observations, None, clean)
        rows = th.nonzero(th.rand(len(observations), device=observations.device) < self.probability).flatten()
        if len(rows) == 0:
            return RobustBatch(observations, None, clean)
        model, adapter = decision.model, decision.score_adapter
        perturbation = self._scaled(epsilon)

        def scores_of(x: th.Tensor) -> th.Tensor:
            return adapter.scores(model, x, self.target, None)

        perturbed = perturbation.perturb(scores_of, observations[rows], clean.actions[rows], low, high, None)  # type: ignore[arg-type]
        adversarial = observations.clone()
        adversarial[rows] = perturbed.detach()
        return RobustBatch(adversarial, None, clean)

    def _scaled(self, epsilon: float) -> Perturbation:
        if epsilon == self.perturbation.epsilon:
            return self.perturbation
        scaled = copy.copy(self.perturbation)
        scaled.epsilon = epsilon
        if hasattr(scaled, "step_size"):
            scaled.step_size = self.perturbation.step_size * epsilon / self.perturbation.epsilon  # type: ignore[attr-defined]
        return scaled
