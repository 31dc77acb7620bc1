"""Robust training objects (one parameter, ``robust=``, of SafeDQN and RobustDQN) and SA-DQN's regulariser."""

from __future__ import annotations

from typing import Any, NamedTuple

import torch as th

from sb3_safedqn._checks import check_integer, check_real, is_real
from sb3_safedqn.attacks.perturbations import keep_larger, project
from sb3_safedqn.robust.bounds import observation_box
from sb3_safedqn.robust.decision import VIOLATION_PARTS, CleanDecision, DecisionBounds

#: How SARegularizer finds the worst case in the ball: PGD (an attack), or a sound bound (IBP, CROWN-IBP, CROWN).
SOLVERS = ("pgd", "ibp", "crown-ibp", "crown")
#: The shapes of the epsilon ramp: linear, or SA-DQN's "smoothed" (polynomial, then linear).
RAMPS = ("linear", "smoothed")
EpsilonSchedule = float | tuple[float, float] | None


class RobustBatch(NamedTuple):
    """What a robust training object returns for one replay batch."""

    observations: th.Tensor  # the observations the TD loss trains on (perturbed by adversarial training)
    loss: th.Tensor | None  # the extra loss (the regulariser), or None
    clean: CleanDecision  # the model's decisions on the batch's clean observations
    #: (batch,) bool: certified by IBP at the step's epsilon, where the step computed it anyway (else None)
    certified: th.Tensor | None = None


class RobustTraining:
    """Base class of the ``robust=`` objects: an l-inf budget ``epsilon``, off for a warm-up and then ramped up.

    :param epsilon: the l-inf budget at the end of the ramp, in the units of the observations the
        model sees (after ``VecNormalize``, if any), >= 0.
    :param epsilon_schedule: how epsilon grows over training, as a function of SB3's progress
        (``1 - progress_remaining``, the fraction of ``learn``'s total timesteps done): a pair
        ``(start, end)`` of fractions (0 until ``start``, the warm-up; then up to ``epsilon`` at
        ``end``), a single fraction ``f`` (the ramp ``(0, f)``), or None (the full epsilon from the start).
    :param epsilon_ramp: the ramp's shape between ``start`` and ``end``: ``"linear"``, or
        ``"smoothed"``, SA-DQN's (from CROWN-IBP's code): t^4 over the first quarter of the ramp,
        then linear, with a continuous slope.
    """

    epsilon_ramp = "linear"  # files saved before the ramp had a shape load with the linear one

    def __init__(self, epsilon: float, epsilon_schedule: EpsilonSchedule = None, epsilon_ramp: str = "linear") -> None:
        self.epsilon = check_real(epsilon, "epsilon", low=0.0, meaning="an l-inf budget")
        self.epsilon_schedule = _check_schedule(epsilon_schedule)
        if epsilon_ramp not in RAMPS:
            raise ValueError(f"epsilon_ramp must be one of {RAMPS}, got {epsilon_ramp!r}")
        self.epsilon_ramp = epsilon_ramp

    def epsilon_at(self, progress_remaining: float) -> float:
        """The budget at SB3's ``_current_progress_remaining`` (1 at the start of training, 0 at the end)."""
        if self.epsilon_schedule is None:
            return self.epsilon
        start, end = self.epsilon_schedule
        done = 1.0 - float(progress_remaining)
        if end == start:
            return self.epsilon if done >= start else 0.0
        ramp = min(max((done - start) / (end - start), 0.0), 1.0)
        return self.epsilon * (_smoothed(ramp) if self.epsilon_ramp == "smoothed" else ramp)

    def setup(self, model: Any) -> DecisionBounds:
        """Check that ``model`` can be trained this way; return its decision bounds.

        :raises ValueError: for a non-Discrete action space, an unsupported network, a callable threshold.
        """
        return DecisionBounds(model)

    def batch(self, decision: DecisionBounds, observations: th.Tensor, epsilon: float, low: th.Tensor,
              high: th.Tensor) -> RobustBatch:  # fmt: skip
        """Robust training's part in one gradient step (called inside ``train``, with gradients on)."""
        raise NotImplementedError

    def _fields(self) -> str:
        return f"epsilon={self.epsilon}, epsilon_schedule={self.epsilon_schedule}{self._ramp_field()}"

    def _ramp_field(self) -> str:
        return "" if self.epsilon_ramp == "linear" else f", epsilon_ramp={self.epsilon_ramp!r}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._fields()})"

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and repr(other) == repr(self)

    def __hash__(self) -> int:
        return hash(repr(self))


def _smoothed(ramp: float, middle: float = 0.25, power: float = 4.0) -> float:
    """SA-DQN's smoothed schedule on [0, 1]: ``alpha t^power`` up to ``middle``, then linear to 1, one slope at ``middle``."""
    alpha = 1.0 / ((1.0 - middle) * power * middle ** (power - 1) + middle**power)
    if ramp < middle:
        return alpha * ramp**power
    at_middle = alpha * middle**power
    return at_middle + (1.0 - at_middle) * (ramp - middle) / (1.0 - middle)


def _check_schedule(schedule: EpsilonSchedule) -> tuple[float, float] | None:
    if schedule is None:
        return None
    if is_real(schedule):
        schedule = (0.0, schedule)  # type: ignore[assignment]
    if not (isinstance(schedule, (tuple, list)) and len(schedule) == 2 and all(is_real(f) for f in schedule)):
        raise ValueError(
            f"epsilon_schedule must be None, a fraction f of training (a linear ramp over the first f) or a pair "
            f"(start, end) of fractions, got {schedule!r}"
        )
    start, end = (check_real(f, "an epsilon_schedule fraction", 0.0, 1.0) for f in schedule)
    if start > end:
        raise ValueError(f"epsilon_schedule (start, end) needs start <= end, got {schedule!r}")
    return start, end


class SARegularizer(RobustTraining):
    """SA-DQN's regulariser (Zhang et al., NeurIPS 2020), extended to SafeDQN's two heads and its threshold rule.

    For each replay observation x, with a* the model's action there, the loss adds
    ``weight * mean(max(R_B(x) + kappa, 0))``, where R_B(x) is the largest *violation* of the decision
    over the l-inf ball B of radius epsilon around x (within the observation bounds): for a DQN
    ``max_{x' in B, b != a*} Q(x', b) - Q(x', a*)``, SA-DQN's action margin; for a SafeDQN the
    violation also covers a*'s margin to the safety threshold and the other actions' (see
    :mod:`sb3_safedqn.robust.decision` and docs/robustness.md). The hinge is SA-DQN's
    ``max(R, -kappa)`` shifted by kappa (the same gradient), so the loss is 0 once every sample's
    decision holds with margin kappa; at epsilon 0 it is 0, as in SA-DQN.

    SA-DQN's names: its ``kappa`` (the regulariser's coefficient, 0.005; 0.01 and 0.02 in its
    other configurations) is ``weight`` here, its ``hinge_c`` (the hinge margin, 1) is ``kappa``
    here, and its ``convex_start_beta`` / ``convex_final_beta`` are ``beta``.

    :param epsilon: the l-inf budget (see :class:`RobustTraining`).
    :param kappa: the hinge's margin (>= 0), in Q units: violations below -kappa are not penalised.
        SA-DQN's hinge_c is 1 on Atari, whose clipped rewards give Q-values of up to about 10; the
        default 0.1 keeps that proportion for Q-values of order 1, like FreeFlight's.
    :param solver: how R_B is found: ``"pgd"`` (projected gradient ascent on R, SA-PGD: a lower
        estimate), or a sound upper bound: ``"ibp"`` (interval bounds, the cheapest),
        ``"crown-ibp"`` (SA-DQN's convex relaxation: CROWN's last pass on IBP's intermediate
        bounds, mixed with IBP by ``beta``) or ``"crown"`` (full CROWN, mixed likewise; the tightest
        and the costliest).
    :param pgd_steps: PGD steps for ``solver="pgd"`` (step size 2.5 * epsilon / steps, random start).
    :param epsilon_schedule: see :class:`RobustTraining`; default off for the first 25% of training,
        then a ramp up to 90% (SA-DQN's Atari schedule: from 1.5M to 5.5M of 6M frames).
    :param weight: the regulariser's coefficient in the loss (SA-DQN's kappa, whose default 0.005 this is), >= 0.
    :param beta: ``(start, final)`` of CROWN-IBP's mixture ``beta * CROWN + (1 - beta) * IBP`` for the
        CROWN solvers, as SA-DQN ties it to the ramp: ``beta = start * (1 - (1 - final) * epsilon_now / epsilon)``,
        so from ``start`` at epsilon 0 to ``start * final`` at the full epsilon (SA-DQN: 1 and 0).
    :param fraction: the share of each batch whose violation is bounded, a random subset drawn at
        each step (SA-DQN: all of it, 1); the TD loss always sees the whole batch.
    :param epsilon_ramp: the ramp's shape (see :class:`RobustTraining`; SA-DQN's is ``"smoothed"``).
    :param violation: which violation the hinge pushes below -kappa: ``"decision"`` (R, SA-DQN's: the
        action cannot change within the ball) or, for a SafeDQN, ``"safety"`` (only -m_{a*}: the chosen
        action stays safe within the ball, what the worst-case safety rule needs to keep acting; the
        goal head is left free to choose among the safe actions). On FreeFlight, R at SA-DQN's weight
        drives SafeDQN to make every other action unsafe, which certifies every decision and stops
        the aircraft (docs/robustness.md).
    """

    beta = (1.0, 0.0)  # defaults for files saved before these parameters existed
    fraction = 1.0
    violation = "decision"

    def __init__(
        self,
        epsilon: float,
        kappa: float = 0.1,
        solver: str = "ibp",
        pgd_steps: int = 10,
        epsilon_schedule: EpsilonSchedule = (0.25, 0.9),
        weight: float = 0.005,
        beta: tuple[float, float] = (1.0, 0.0),
        fraction: float = 1.0,
        epsilon_ramp: str = "linear",
        violation: str = "decision",
    ) -> None:
        super().__init__(epsilon, epsilon_schedule, epsilon_ramp)
        if violation not in VIOLATION_PARTS:
            raise ValueError(f"violation must be one of {VIOLATION_PARTS}, got {violation!r}")
        self.violation = violation
        self.kappa = check_real(kappa, "kappa", low=0.0, meaning="the hinge margin")
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        self.solver = solver
        self.pgd_steps = check_integer(pgd_steps, "pgd_steps", minimum=1)
        self.weight = check_real(weight, "weight", low=0.0)
        if not (isinstance(beta, (tuple, list)) and len(beta) == 2 and all(is_real(b) for b in beta)):
            raise ValueError(f"beta must be a pair (start, final) of numbers in [0, 1], got {beta!r}")
        self.beta = tuple(check_real(b, "a beta of CROWN-IBP's mixture", 0.0, 1.0) for b in beta)  # type: ignore[assignment]
        self.fraction = check_real(fraction, "fraction", 0.0, 1.0, low_open=True, meaning="the share of a batch regularised")

    def _fields(self) -> str:
        fields = (f"epsilon={self.epsilon}, kappa={self.kappa}, solver={self.solver!r}, pgd_steps={self.pgd_steps}, "
                  f"epsilon_schedule={self.epsilon_schedule}, weight={self.weight}")  # fmt: skip
        if self.beta != (1.0, 0.0):
            fields += f", beta={self.beta}"
        if self.fraction != 1.0:
            fields += f", fraction={self.fraction}"
        if self.violation != "decision":
            fields += f", violation={self.violation!r}"
        return fields + self._ramp_field()

    def setup(self, model: Any) -> DecisionBounds:
        decision = super().setup(model)
        decision.check_part(self.violation)  # "safety" needs a safety head
        return decision

    def beta_at(self, epsilon: float) -> float:
        """CROWN-IBP's mixture at the budget ``epsilon`` (1 at epsilon 0 with the defaults, 0 at the full epsilon)."""
        start, final = self.beta
        share = min(epsilon / self.epsilon, 1.0) if self.epsilon > 0 else 1.0
        return start * (1.0 - (1.0 - final) * share)

    def batch(self, decision: DecisionBounds, observations: th.Tensor, epsilon: float, low: th.Tensor,
              high: th.Tensor) -> RobustBatch:  # fmt: skip
        clean = decision.decide(observations)
        if epsilon < th.finfo(th.float32).tiny:
            return RobustBatch(observations, observations.new_zeros(()), clean)
        if self.fraction < 1.0:
            count = max(1, round(self.fraction * len(observations)))
            rows = th.randperm(len(observations), device=observations.device)[:count]
            subset = CleanDecision(clean.actions[rows], None if clean.empty is None else clean.empty[rows], clean.scale[rows])
            violation = self.worst_violation(decision, observations[rows], subset, epsilon, low, high)
            return RobustBatch(observations, self._hinge(violation), clean)
        violation = self.worst_violation(decision, observations, clean, epsilon, low, high)
        certified = (violation < 0).detach() if self.solver != "pgd" else None  # a sound bound is the certificate
        return RobustBatch(observations, self._hinge(violation), clean, certified)

    def worst_violation(self, decision: DecisionBounds, observations: th.Tensor, clean: CleanDecision, epsilon: float,
                        low: th.Tensor, high: th.Tensor) -> th.Tensor:  # fmt: skip
        """R_B per observation: the solver's bound, or its value at the point PGD finds (differentiable in the weights)."""
        if self.solver == "pgd":
            adversarial = violation_pgd(decision, observations, clean, epsilon, low, high, self.pgd_steps, part=self.violation)
            return decision.violation(adversarial, clean, self.violation)
        box = observation_box(observations, epsilon, low, high)
        if self.solver == "ibp":
            return decision.violation_bound(box, clean, part=self.violation)
        return decision.violation_bound(box, clean, method=self.solver, beta=self.beta_at(epsilon), part=self.violation)

    def loss(self, decision: DecisionBounds, observations: th.Tensor, clean: CleanDecision, epsilon: float,
             low: th.Tensor, high: th.Tensor) -> th.Tensor:  # fmt: skip
        """``weight * mean(max(R_B + kappa, 0))`` over the whole batch; exactly 0 at epsilon 0."""
        if epsilon < th.finfo(th.float32).tiny:
            return observations.new_zeros(())
        return self._hinge(self.worst_violation(decision, observations, clean, epsilon, low, high))

    def _hinge(self, violation: th.Tensor) -> th.Tensor:
        return self.weight * th.clamp(violation + self.kappa, min=0.0).mean()


def violation_pgd(decision: DecisionBounds, observations: th.Tensor, clean: CleanDecision, epsilon: float,
                  low: th.Tensor, high: th.Tensor, steps: int, restarts: int = 1,
                  generator: th.Generator | None = None, part: str = "decision") -> th.Tensor:  # fmt: skip
    """Observations in the ball (and the bounds) that ascend the decision's violation R (or its ``part``) by PGD.

    Sign-gradient steps of 2.5 * epsilon / steps from a uniform random start, projected after each
    step (as :class:`~sb3_safedqn.attacks.PGD`); with ``restarts`` > 1, the start whose end point has
    the largest violation, per observation. Gradients are taken with respect to the observations only.
    """
    step_size = 2.5 * epsilon / steps
    best, best_violation = observations.detach(), None
    for _ in range(restarts):
        noise = th.rand(observations.shape, generator=generator, dtype=observations.dtype, device=observations.device)
        x = project(observations + epsilon * (2 * noise - 1), observations, epsilon, low, high).detach()
        for _ in range(steps):
            x.requires_grad_(True)
            (gradient,) = th.autograd.grad(decision.violation(x, clean, part).sum(), x)
            x = project(x.detach() + step_size * gradient.sign(), observations, epsilon, low, high).detach()
        with th.no_grad():
            value = decision.violation(x, clean, part)
        best, best_violation = keep_larger(best, best_violation, x, value)
    return best.detach()
