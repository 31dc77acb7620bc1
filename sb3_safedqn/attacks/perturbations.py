"""l-infinity observation perturbations: FGSM and PGD on the cross-entropy of the model's action scores."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch as th
from torch.nn import functional as F

from sb3_safedqn._checks import check_bool, check_integer, check_real

ScoresOf = Callable[[th.Tensor], th.Tensor]


class Perturbation:
    """Base class: ``perturb`` returns observations within ``epsilon`` (l-inf) of the clean ones and within the bounds.

    :param epsilon: the l-inf budget, in the units of the observations the model sees (>= 0).
    :param targeted: False (default): push away from the model's clean action (ascend the
        cross-entropy to it). True: pull towards the least-preferred action (descend the
        cross-entropy to it).
    """

    def __init__(self, epsilon: float, targeted: bool = False) -> None:
        self.epsilon = check_real(epsilon, "epsilon", low=0.0, meaning="an l-inf budget")
        self.targeted = check_bool(targeted, "targeted")

    def _gradient_sign(self, scores_of: ScoresOf, x: th.Tensor, labels: th.Tensor) -> th.Tensor:
        # enable_grad: an attack stepped inside a caller's th.no_grad() still has its input gradient.
        with th.enable_grad():
            x = x.detach().requires_grad_(True)
            loss = F.cross_entropy(scores_of(x), labels, reduction="sum")
            # autograd.grad with inputs=x only: the model's parameters get no .grad.
            (gradient,) = th.autograd.grad(loss, x)
        direction = gradient.sign()
        return -direction if self.targeted else direction

    def bind(self, model: Any) -> None:
        """Called by :class:`~sb3_safedqn.attacks.VecAttack` with the model under attack, for a perturbation
        whose loss needs more of the model than the scores (``sb3_safedqn.robust.ViolationPGD``); a no-op here."""

    def perturb(
        self,
        scores_of: ScoresOf,
        clean: th.Tensor,
        labels: th.Tensor,
        low: th.Tensor,
        high: th.Tensor,
        generator: th.Generator,
    ) -> th.Tensor:
        """:param scores_of: differentiable (batch, n_actions) scores of a batch of observations.
        :param clean: (batch, *obs_shape) float observations.
        :param labels: (batch,) the clean action (untargeted) or the least-preferred one (targeted).
        :param low: per-feature lower bounds (may be -inf), broadcastable to ``clean``.
        :param high: per-feature upper bounds (may be +inf).
        :param generator: random source for random starts.
        """
        raise NotImplementedError


def keep_larger(
    best: th.Tensor, best_value: th.Tensor | None, candidate: th.Tensor, value: th.Tensor
) -> tuple[th.Tensor, th.Tensor]:
    """Per observation (the first dimension), ``candidate`` where its ``value`` is larger than ``best_value``
    (every one when there is no best yet): the bookkeeping of random restarts."""
    if best_value is None:
        return candidate, value
    better = value > best_value
    return th.where(better.view(-1, *([1] * (candidate.dim() - 1))), candidate, best), th.maximum(value, best_value)


def project(x: th.Tensor, clean: th.Tensor, epsilon: float, low: th.Tensor, high: th.Tensor) -> th.Tensor:
    """Into the epsilon-ball around ``clean`` and then into the bounds (which only shrinks the step)."""
    x = th.minimum(th.maximum(x, clean - epsilon), clean + epsilon)
    return th.minimum(th.maximum(x, low), high)


class FGSM(Perturbation):
    """Fast gradient sign method: x' = clip(x + epsilon * sign(grad_x J)), one step."""

    def perturb(
        self,
        scores_of: ScoresOf,
        clean: th.Tensor,
        labels: th.Tensor,
        low: th.Tensor,
        high: th.Tensor,
        generator: th.Generator,
    ) -> th.Tensor:
        step = self._gradient_sign(scores_of, clean, labels)
        # A sign step of size epsilon never leaves the epsilon-ball: only the bounds need clipping.
        return th.clamp(clean + self.epsilon * step, low, high)

    def __repr__(self) -> str:
        return f"FGSM(epsilon={self.epsilon}, targeted={self.targeted})"


class PGD(Perturbation):
    """Projected gradient descent (iterated FGSM with projection onto the epsilon-ball and the bounds).

    :param epsilon: the l-inf budget.
    :param steps: number of gradient steps (>= 1).
    :param step_size: size of each step; default ``2.5 * epsilon / steps`` (Madry et al.).
    :param random_start: start from a uniform point of the epsilon-ball.
    :param targeted: see :class:`Perturbation`.
    :param restarts: independent random starts (>= 1; more than one needs ``random_start``). Per
        observation the end point with the best loss is kept: the largest cross-entropy to the clean
        action (untargeted) or the smallest to the target action (targeted), Madry et al.'s restarts.
    """

    def __init__(
        self,
        epsilon: float,
        steps: int = 10,
        step_size: float | None = None,
        random_start: bool = True,
        targeted: bool = False,
        restarts: int = 1,
    ) -> None:
        super().__init__(epsilon, targeted)
        self.steps = check_integer(steps, "steps", minimum=1)
        self.restarts = check_integer(restarts, "restarts", minimum=1)
        if step_size is None:
            self.step_size = 2.5 * self.epsilon / self.steps
        else:
            self.step_size = check_real(step_size, "step_size", 0.0, low_open=True)
        self.random_start = check_bool(random_start, "random_start")
        if self.restarts > 1 and not self.random_start:
            raise ValueError(f"PGD restarts={self.restarts} needs random_start=True: without it every restart is the same")

    def perturb(
        self,
        scores_of: ScoresOf,
        clean: th.Tensor,
        labels: th.Tensor,
        low: th.Tensor,
        high: th.Tensor,
        generator: th.Generator,
    ) -> th.Tensor:
        if self.restarts == 1 or self.epsilon == 0:
            return self._run(scores_of, clean, labels, low, high, generator)
        best, best_loss = clean, None
        for _ in range(self.restarts):
            x = self._run(scores_of, clean, labels, low, high, generator)
            with th.no_grad():
                loss = F.cross_entropy(scores_of(x), labels, reduction="none")
            best, best_loss = keep_larger(best, best_loss, x, -loss if self.targeted else loss)
        return best

    def _run(self, scores_of: ScoresOf, clean: th.Tensor, labels: th.Tensor, low: th.Tensor, high: th.Tensor,
             generator: th.Generator) -> th.Tensor:  # fmt: skip
        """One PGD run from one (random) start."""
        x = clean
        if self.random_start and self.epsilon > 0:
            noise = th.rand(clean.shape, generator=generator, dtype=clean.dtype, device=clean.device) * 2 - 1
            x = project(clean + self.epsilon * noise, clean, self.epsilon, low, high)
        for _ in range(self.steps):
            x = project(x + self.step_size * self._gradient_sign(scores_of, x, labels), clean, self.epsilon, low, high)
        return x.detach()

    def __repr__(self) -> str:
        return (f"PGD(epsilon={self.epsilon}, steps={self.steps}, step_size={self.step_size}, "
                f"random_start={self.random_start}, restarts={self.restarts})")  # fmt: skip
