"""The part of robust training that SafeDQN and RobustDQN share: a mixin over SB3's DQN."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

# The attacks' own mapping of the bounds through the wrappers: robust training and the attacks clip alike.
from sb3_safedqn.attacks.wrapper import _model_side_bounds
from sb3_safedqn.robust.bounds import observation_box
from sb3_safedqn.robust.decision import CleanDecision, DecisionBounds
from sb3_safedqn.robust.regularizers import RobustBatch, RobustTraining


def check_robust(robust: Any) -> RobustTraining | None:
    """``robust`` itself, or a TypeError that names what it accepts."""
    if robust is not None and not isinstance(robust, RobustTraining):
        raise TypeError(
            "robust must be None, an sb3_safedqn.robust.SARegularizer or an sb3_safedqn.robust.AdversarialTraining, "
            f"got {robust!r}"
        )
    return robust


class RobustTrainingMixin:
    """Robust training hooks for a DQN-like algorithm with a ``robust`` attribute (None: plain training).

    The algorithm's ``train`` calls :meth:`_robust_batch` on each sampled batch (it returns the
    observations to compute the TD loss on and the extra loss) and :meth:`_record_robust` once at
    the end. The budget follows ``robust.epsilon_at(_current_progress_remaining)``, a function of
    what ``save`` keeps, and is reported by ``schedule_state()`` so that a resumed run continues it.
    """

    robust: RobustTraining | None = None
    _robust_decision: DecisionBounds | None = None

    def _setup_robust(self) -> None:
        """Validate ``robust`` against the model (after the policy is built; also on ``load``)."""
        check_robust(self.robust)
        self._robust_decision = None if self.robust is None else self.robust.setup(self)
        self._robust_logs: list[th.Tensor] = []
        self._robust_last: tuple[th.Tensor, CleanDecision, th.Tensor | None] | None = None

    @property
    def robust_epsilon(self) -> float:
        """The robust training budget now (0 without ``robust``)."""
        if self.robust is None:
            return 0.0
        return self.robust.epsilon_at(self._current_progress_remaining)  # type: ignore[attr-defined]

    def observation_bounds(self) -> tuple[th.Tensor, th.Tensor]:
        """Per-feature bounds of the observations the networks see: the observation space's, mapped through
        the VecNormalize (or VecFrameStack) of the model's env as :class:`~sb3_safedqn.attacks.VecAttack` maps them."""
        env = getattr(self, "env", None)
        if env is not None:
            low, high = _model_side_bounds(env)
        else:
            space = self.observation_space  # type: ignore[attr-defined]
            assert isinstance(space, spaces.Box)
            low, high = space.low, space.high
        device = self.device  # type: ignore[attr-defined]
        return th.as_tensor(np.asarray(low, dtype=np.float32), device=device), th.as_tensor(
            np.asarray(high, dtype=np.float32), device=device
        )

    def _robust_batch(self, observations: th.Tensor, bounds: tuple[th.Tensor, th.Tensor] | None) -> RobustBatch | None:
        """Robust training's share of one gradient step, or None without ``robust``."""
        if self.robust is None:
            return None
        if self._robust_decision is None:
            self._setup_robust()
        assert bounds is not None and self._robust_decision is not None
        epsilon = self.robust_epsilon
        result = self.robust.batch(self._robust_decision, observations.float(), epsilon, *bounds)
        if result.loss is not None:
            self._robust_logs.append(result.loss.detach())
        self._robust_last = (observations, result.clean, result.certified)
        return result

    def _record_robust(self, bounds: tuple[th.Tensor, th.Tensor] | None) -> None:
        """Log train/robust_loss, train/robust_epsilon and train/certified_fraction (IBP, the last batch)."""
        if self.robust is None or self._robust_last is None:
            return
        epsilon = self.robust_epsilon
        logger = self.logger  # type: ignore[attr-defined]
        if self._robust_logs:
            logger.record("train/robust_loss", float(th.stack(self._robust_logs).mean()))
        logger.record("train/robust_epsilon", epsilon)
        observations, clean, certified = self._robust_last
        assert bounds is not None and self._robust_decision is not None
        if certified is None:  # not a by-product of the step (PGD, adversarial training): one IBP pass
            with th.no_grad():
                box = observation_box(observations.float(), epsilon, *bounds)
                certified = self._robust_decision.violation_bound(box, clean) < 0
        logger.record("train/certified_fraction", float(certified.float().mean()))
        self._robust_logs, self._robust_last = [], None

    def _excluded_save_params(self) -> list[str]:
        # The decision bounds hold the model itself; they are rebuilt from ``robust`` when the file is loaded.
        return [*super()._excluded_save_params(), "_robust_decision", "_robust_logs", "_robust_last"]  # type: ignore[misc]

    def schedule_state(self) -> dict[str, float]:
        state = super().schedule_state()  # type: ignore[misc]
        if self.robust is not None:
            state["robust_epsilon"] = self.robust_epsilon
        return state
