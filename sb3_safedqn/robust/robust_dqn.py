"""RobustDQN: SB3's DQN with robust training against observation attacks (``robust=``)."""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.type_aliases import GymEnv
from torch.nn import functional as F

from sb3_safedqn.common.dqn_arguments import check_dqn_arguments
from sb3_safedqn.common.resume import ResumableOffPolicy
from sb3_safedqn.robust.regularizers import RobustTraining
from sb3_safedqn.robust.training import RobustTrainingMixin, check_robust


# ResumableOffPolicy.learn takes SB3's learn arguments after log_interval as keywords (**kwargs), DQN's positionally too.
class RobustDQN(RobustTrainingMixin, ResumableOffPolicy, DQN):  # type: ignore[misc]  # learn: see above
    """SB3's :class:`~stable_baselines3.dqn.DQN` with robust training, for users of plain DQN.

    It takes every DQN parameter with the same meaning, and ``robust``: an
    :class:`~sb3_safedqn.robust.SARegularizer` (SA-DQN: the TD loss plus the regulariser on the
    action margin within the l-inf ball) or an :class:`~sb3_safedqn.robust.AdversarialTraining`
    (the TD loss on perturbed observations). With ``robust=None`` it trains exactly as DQN does.
    Like SafeDQN it resumes losslessly from a checkpoint taken at any step
    (:class:`~sb3_safedqn.common.resume.ResumableOffPolicy`), and ``schedule_state()`` reports the
    robust budget. Policies: DQN's ``MlpPolicy`` (interval bounds cover MLPs on Box observations).
    DQN's arguments are checked as SafeDQN checks them (:mod:`sb3_safedqn.common.dqn_arguments`).

    :param robust: see above.
    """

    def __init__(self, policy: Any, env: GymEnv | str, *args: Any, robust: RobustTraining | None = None,
                 **kwargs: Any) -> None:  # fmt: skip
        # An env id is made here, as SB3 would make it, so that it meets the same check as an env object.
        verbose = kwargs.get("verbose", 0)
        env = maybe_make_env(env, verbose) if isinstance(env, str) else env
        if env is not None and not isinstance(env.action_space, spaces.Discrete):
            raise ValueError(f"RobustDQN needs a Discrete action space (one Q-value per action), got {env.action_space}")
        arguments = inspect.signature(DQN.__init__).bind(self, policy, env, *args, **kwargs).arguments
        check_dqn_arguments(arguments, "RobustDQN")
        self.robust = check_robust(robust)
        super().__init__(policy, env, *args, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        self._setup_robust()

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        # Rewrites DQN.train (SB3 2.x) to add robust training inside the gradient step, where no hook
        # exists: the batch's observations may be perturbed (adversarial training) and the regulariser
        # is added to the TD loss before backward. Everything else is DQN.train's, line for line.
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        bounds = self.observation_bounds() if self.robust is not None else None
        losses = []
        for _ in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
            robust = self._robust_batch(replay_data.observations, bounds)
            observations = replay_data.observations if robust is None else robust.observations
            with th.no_grad():
                next_q_values = self.q_net_target(replay_data.next_observations)
                next_q_values, _ = next_q_values.max(dim=1)
                next_q_values = next_q_values.reshape(-1, 1)
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values
            current_q_values = self.q_net(observations)
            current_q_values = th.gather(current_q_values, dim=1, index=replay_data.actions.long())
            loss = F.smooth_l1_loss(current_q_values, target_q_values)
            losses.append(loss.item())
            if robust is not None and robust.loss is not None:
                loss = loss + robust.loss
            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        self._record_robust(bounds)
