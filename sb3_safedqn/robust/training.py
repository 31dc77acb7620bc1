"""The part of robust training that SafeDQN and RobustDQN share: a mixin over SB3's DQN."""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule

from sb3_safedqn._checks import check_integer, check_real

# The attacks' own mapping of the bounds through the wrappers: robust training and the attacks clip alike.
from sb3_safedqn.attacks.wrapper import _model_side_bounds
from sb3_safedqn.robust.bounds import observation_box
from sb3_safedqn.robust.decision import CleanDecision, DecisionBounds
from sb3_safedqn.robust.regularizers import RobustBatch, RobustTraining

SelfRobust = TypeVar("SelfRobust", bound="RobustTrainingMixin")

#: Fine-tuning's exploration by default: RADIAL-DQN's, a constant 1% of random actions (its final rate, reached at once).
FINE_TUNING_EXPLORATION = 0.01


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
    #: Collect the ``learning_starts`` warm-up with the model's own epsilon-greedy policy rather than uniformly
    #: random actions (set by :meth:`fine_tune`: a trained model's warm-up should be its own experience).
    warmup_with_policy = False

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

    def _sample_action(self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
                       ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        # OffPolicyAlgorithm._sample_action draws uniform actions before learning_starts; a fine-tuned model acts itself.
        if self.warmup_with_policy:
            learning_starts = 0
        return super()._sample_action(learning_starts, action_noise, n_envs)  # type: ignore[misc]

    def fine_tune(
        self: SelfRobust,
        total_timesteps: int,
        robust: RobustTraining | None,
        exploration_initial_eps: float = FINE_TUNING_EXPLORATION,
        exploration_final_eps: float = FINE_TUNING_EXPLORATION,
        exploration_fraction: float = 0.1,
        learning_starts: int | None = None,
        learning_rate: float | Schedule | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "fine_tune",
        progress_bar: bool = False,
    ) -> SelfRobust:
        """Robust fine-tuning of a trained model, the field's warm start: set ``robust`` and learn on.

        RADIAL-DQN (Oikarinen et al., NeurIPS 2021) always fine-tunes a converged natural model,
        with exploration nearly off and the budget ramped up; SA-DQN's regulariser is off for a
        warm-up and then ramped. This call does that to any trained SafeDQN or RobustDQN::

            model = SafeDQN.load("natural.zip", env=env)
            model.fine_tune(200_000, robust=SARegularizer(0.01, solver="crown-ibp", epsilon_schedule=(0.1, 0.8)))
            model.save("robust.zip")

        It sets ``model.robust`` (the defence), replaces the exploration schedule by one meant for
        fine-tuning, and calls ``learn(total_timesteps, reset_num_timesteps=True)``: the timestep
        count restarts, so the robust ramp (``epsilon_schedule``'s fractions) and the exploration
        schedule run over the fine-tuning budget. The warm-up of ``learning_starts`` transitions,
        if any, is collected by the model's own epsilon-greedy policy (``warmup_with_policy``), not
        by uniform actions. The weights, the optimizer's state and the target network carry on;
        the replay buffer is the model's own, of the class and conventions it was built with (for a
        SafeDQN, a ``SafetyReplayBuffer`` that stores ``info[safety_key]``): empty after ``load``,
        or the natural run's after ``load_replay_buffer``. Every setting is an attribute that
        ``save`` keeps, so an interrupted fine-tuning resumes with
        ``load(...).learn(remaining, reset_num_timesteps=False)``.

        :param total_timesteps: the fine-tuning budget (env steps, all envs together).
        :param robust: the defence (:class:`~sb3_safedqn.robust.SARegularizer`,
            :class:`~sb3_safedqn.robust.AdversarialTraining`), or None to fine-tune plainly.
        :param exploration_initial_eps: the random-action rate at the start (RADIAL-DQN: 0.01).
        :param exploration_final_eps: the rate after ``exploration_fraction`` of the budget (RADIAL-DQN: 0.01).
        :param exploration_fraction: the fraction of the budget over which the rate goes linearly from the
            initial to the final value, in (0, 1].
        :param learning_starts: transitions to collect (with the model's policy) before training resumes;
            default 0 when the replay buffer already holds the model's ``learning_starts``, else the model's.
        :param learning_rate: a new learning rate or schedule (default: the model's).
        :param callback: as for ``learn``.
        :param log_interval: as for ``learn``.
        :param tb_log_name: as for ``learn``.
        :param progress_bar: as for ``learn``.
        :return: the model, fine-tuned.
        :raises ValueError: for a model without an env, a bad rate, fraction, budget or ``learning_starts``, or a
            defence the model cannot use (the model is then unchanged).
        :raises TypeError: for a ``robust`` that is not a defence.
        """
        self.setup_fine_tuning(total_timesteps, robust, exploration_initial_eps, exploration_final_eps,
                               exploration_fraction, learning_starts, learning_rate)  # fmt: skip
        model: Any = self
        return model.learn(total_timesteps, callback=callback, log_interval=log_interval, tb_log_name=tb_log_name,
                           reset_num_timesteps=True, progress_bar=progress_bar)  # fmt: skip

    def setup_fine_tuning(
        self: SelfRobust,
        total_timesteps: int,
        robust: RobustTraining | None,
        exploration_initial_eps: float = FINE_TUNING_EXPLORATION,
        exploration_final_eps: float = FINE_TUNING_EXPLORATION,
        exploration_fraction: float = 0.1,
        learning_starts: int | None = None,
        learning_rate: float | Schedule | None = None,
    ) -> SelfRobust:
        """Everything :meth:`fine_tune` sets before it calls ``learn``, for a caller that runs ``learn`` itself
        (with its own callbacks, or resumably): then call ``learn(total_timesteps, reset_num_timesteps=True)``,
        or set ``num_timesteps`` to 0 and call it with ``reset_num_timesteps=False``. The parameters are
        :meth:`fine_tune`'s.

        :return: the model, ready to be fine-tuned.
        :raises ValueError: as :meth:`fine_tune` (the model is then unchanged).
        :raises TypeError: as :meth:`fine_tune`.
        """
        if getattr(self, "env", None) is None:
            raise ValueError(
                "fine_tune needs an env to collect transitions in: load the model with env=... "
                "(SafeDQN.load(path, env=env)) or call model.set_env(env) first"
            )
        check_integer(total_timesteps, "total_timesteps", minimum=1)
        check_real(exploration_initial_eps, "exploration_initial_eps", 0.0, 1.0, meaning="a random-action probability")
        check_real(exploration_final_eps, "exploration_final_eps", 0.0, 1.0, meaning="a random-action probability")
        check_real(exploration_fraction, "exploration_fraction", 0.0, 1.0, low_open=True,
                   meaning="the fraction of the fine-tuning budget over which exploration decays")  # fmt: skip
        if learning_starts is not None:
            check_integer(learning_starts, "learning_starts", minimum=0)
        if learning_rate is not None and not callable(learning_rate):
            check_real(learning_rate, "learning_rate", 0.0, meaning="or a schedule")
        previous = self.robust
        self.robust = check_robust(robust)
        try:
            self._setup_robust()
        except BaseException:
            self.robust = previous
            self._setup_robust()
            raise
        model: Any = self
        model.exploration_initial_eps, model.exploration_final_eps = exploration_initial_eps, exploration_final_eps
        model.exploration_fraction = exploration_fraction
        model.exploration_schedule = LinearSchedule(exploration_initial_eps, exploration_final_eps, exploration_fraction)
        if learning_starts is None:
            buffer = model.replay_buffer
            filled = buffer is not None and buffer.size() >= max(model.learning_starts, 1)
            learning_starts = 0 if filled else model.learning_starts
        model.learning_starts = learning_starts
        if learning_rate is not None:
            model.learning_rate = learning_rate
            model._setup_lr_schedule()
        self.warmup_with_policy = True
        return self

    def schedule_state(self) -> dict[str, float]:
        state = super().schedule_state()  # type: ignore[misc]
        if self.robust is not None:
            state["robust_epsilon"] = self.robust_epsilon
        return state
