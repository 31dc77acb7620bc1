"""SafeDQN: a DQN that learns a goal Q and a safety Q from a split reward and acts by a safety threshold."""

from __future__ import annotations

import io
import pathlib
import warnings
import zipfile
from collections.abc import Iterable
from typing import Any, ClassVar, NamedTuple, TypeVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, Schedule
from torch.nn import functional as F

from sb3_safedqn._checks import check_bool
from sb3_safedqn.common.buffers import (
    SafetyDictReplayBuffer,
    SafetyNStepReplayBuffer,
    SafetyReplayBuffer,
    SafetyReplayBufferSamples,
    SafetyRewardStorage,
)
from sb3_safedqn.common.dqn_arguments import check_dqn_arguments
from sb3_safedqn.common.resume import ResumableOffPolicy
from sb3_safedqn.common.safety import DEFAULT_THRESHOLD, ThresholdSpec, safe_actions
from sb3_safedqn.explanation import SafetyExplanation, build_explanation
from sb3_safedqn.robust.regularizers import RobustTraining
from sb3_safedqn.robust.selection import WorstCaseSafety
from sb3_safedqn.robust.training import RobustTrainingMixin, check_robust
from sb3_safedqn.safedqn.policies import (
    GOAL,
    SAFETY,
    CnnPolicy,
    MlpPolicy,
    MultiInputPolicy,
    SafeDQNPolicy,
    SafeQNetwork,
)

SelfSafeDQN = TypeVar("SelfSafeDQN", bound="SafeDQN")
BOOTSTRAPS = ("joint", "independent")


class SafeTDLosses(NamedTuple):
    goal_loss: th.Tensor
    safety_loss: th.Tensor
    safety_value: th.Tensor  # mean V_safety of the batch, for logging


def safe_td_losses(
    q_net: SafeQNetwork,
    q_net_target: SafeQNetwork,
    data: SafetyReplayBufferSamples,
    gamma: float | th.Tensor,
    bootstrap: str,
    fused: bool | None = None,
) -> SafeTDLosses:
    """The two heads' Huber TD losses on one batch.

    Each head learns its own reward: the goal head from ``goal_rewards``, the safety head from
    ``safety_rewards``. With ``bootstrap="joint"`` the online networks pick the next action by the
    safety rule and the target networks evaluate both heads there, so that Q_goal + Q_safety is the
    value of the policy that acts; with ``"independent"`` each head bootstraps from its own max.

    :param gamma: the bootstrap's discount: a number, or one per sample, shape (batch, 1) (gamma^k for
        n-step windows of k steps, the buffer's ``discounts``).
    :param fused: evaluate the networks fused or one member at a time (None: the networks' setting).
    """
    # Both heads are computed stacked, (2, batch, n_actions) with GOAL and SAFETY first, so that
    # the targets, the gathers and the Huber loss are one operation each for both.
    batch = data.actions.shape[0]
    actions = data.actions.long().view(1, batch, 1).expand(2, batch, 1)
    with th.no_grad():
        if bootstrap == "joint":
            # The online pass over next_obs only picks a': outside the graph, so backward covers the batch
            # alone, and in one pass with the target network's, which evaluates a'.
            next_online, next_target = q_net.paired_q_values(q_net_target, data.next_observations, fused=fused)
            next_actions = safe_actions(next_online[GOAL], next_online[SAFETY], q_net.threshold)
            next_value = next_target.gather(2, next_actions.view(1, batch, 1).expand(2, batch, 1))
        else:
            next_target, _ = q_net_target.stacked_q_values(data.next_observations, fused=fused)
            next_value = next_target.max(dim=2, keepdim=True).values
        rewards = th.stack([data.goal_rewards, data.safety_rewards])  # (2, batch, 1), in GOAL, SAFETY order
        target = rewards + (1 - data.dones) * gamma * next_value
    current, values = q_net.stacked_q_values(data.observations, fused=fused)
    losses = F.smooth_l1_loss(current.gather(2, actions), target, reduction="none").mean(dim=(1, 2))
    return SafeTDLosses(losses[GOAL], losses[SAFETY], values[SAFETY].detach().mean())


class _NotASafeDQNPolicy(ValueError):
    """SafeDQN was given (or a file holds) a policy that is not a SafeDQNPolicy."""


class SafeDQN(RobustTrainingMixin, ResumableOffPolicy, DQN):
    """
    Safety-aware Deep Q-Network (SafeDQN), after Wang et al., "Explainable and Safe Reinforcement
    Learning for Autonomous Air Mobility" (IEEE T-ITS).

    It learns a goal Q-function from ``r_goal = reward - info[safety_key]`` and a safety
    Q-function from ``r_safety = info[safety_key]``, and acts by the safety-threshold rule: among
    the actions whose safety Q-value reaches the threshold, the one with the highest
    Q_goal + Q_safety. It takes all of :class:`~stable_baselines3.dqn.DQN`'s parameters with the
    same meaning; the ones below are new.

    :param safety_key: the ``info`` key that holds the safety part of the reward. Every step must
        report a finite number <= 0 there; the first that does not raises
        :class:`~sb3_safedqn.common.safety.SafetyRewardError`.
    :param safety_threshold: the threshold delta(x). The margin rules know indifference:
        ``"margin:tau"`` keeps the actions whose safety Q-value is within tau of the best, and
        ``"mean-margin:tau"`` takes delta = min(mean, max - tau); tau is absolute, or ``"p%"`` of the
        largest safety penalty seen in training (every action is safe until one is seen). The
        paper's ``"mean"``, ``"median"``, ``"quantile:q"``, a fixed number, or a callable on the
        (batch, n_actions) safety Q-values returning one threshold per observation, are also accepted.
        The default is :data:`~sb3_safedqn.common.safety.DEFAULT_THRESHOLD` (see docs/safedqn.md).
    :param bootstrap: ``"joint"`` (default: both heads evaluated at the next action the safety rule
        picks) or ``"independent"`` (each head bootstraps from its own max, like the reference code).
    :param safe_exploration: draw the epsilon-greedy random actions from the safe set only
        (after ``learning_starts``; warm-up actions stay uniform).
    :param robust: robust training against observation attacks: an
        :class:`~sb3_safedqn.robust.SARegularizer` (adds the regulariser to the TD losses) or an
        :class:`~sb3_safedqn.robust.AdversarialTraining` (TD losses on perturbed observations);
        None (default) trains as before. See docs/robustness.md.
    :param robust_selection: act by the worst-case safety rule: an action counts as safe only if a
        sound lower bound of its safety margin over the l-inf ball of this radius (in the units the
        model sees, after ``VecNormalize``) clears 0 (a number: CROWN bounds; or a
        :class:`~sb3_safedqn.robust.WorstCaseSafety`, for instance with the cheaper ``method="ibp"``).
        None (default): the safety rule itself. It needs no retraining, and can be set on a trained model
        (``model.robust_selection = 0.01``, or ``SafeDQN.load(path, robust_selection=0.01)``); see
        docs/robustness.md.

    See :class:`~stable_baselines3.dqn.DQN` for the other parameters. ``n_steps > 1`` gives n-step
    returns as DQN's do, with each reward part summed on its own over the window
    (:class:`~sb3_safedqn.common.buffers.SafetyNStepReplayBuffer`); the joint bootstrap evaluates both
    heads at s_{t+n}, at the action the rule picks there. It combines with every defence (``robust``,
    ``robust_selection``, :meth:`fine_tune`) and with a callable threshold. SafeDQN accepts every
    value DQN gives a meaning (``tau=0``, ``gradient_steps=-1``, an infinite ``max_grad_norm``, ...)
    and refuses, with a ``ValueError`` that names it, every value DQN breaks on or silently replaces
    (:mod:`sb3_safedqn.common.dqn_arguments`).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    # SB3's DQN types these as DQNPolicy and QNetwork; SafeDQN's policy is a BasePolicy with the same interface.
    policy: SafeDQNPolicy  # type: ignore[assignment]
    q_net: SafeQNetwork  # type: ignore[assignment]
    q_net_target: SafeQNetwork  # type: ignore[assignment]
    replay_buffer: SafetyReplayBuffer | SafetyDictReplayBuffer

    def __init__(
        self,
        policy: str | type[SafeDQNPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 32,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        target_update_interval: int = 10000,
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        max_grad_norm: float = 10,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        safety_key: str = "safety_reward",
        safety_threshold: ThresholdSpec = DEFAULT_THRESHOLD,
        bootstrap: str = "joint",
        safe_exploration: bool = False,
        robust: RobustTraining | None = None,
        robust_selection: float | WorstCaseSafety | None = None,
        _init_setup_model: bool = True,
    ) -> None:
        # An env id is made here, as SB3 would make it, so that it meets the same checks as an env object.
        env = maybe_make_env(env, verbose) if isinstance(env, str) else env
        if env is not None and not isinstance(env.action_space, spaces.Discrete):
            raise ValueError(
                f"SafeDQN needs a Discrete action space (one goal and one safety Q-value per action), got {env.action_space}"
            )
        if not isinstance(safety_key, str) or not safety_key:
            raise ValueError(f"safety_key must be a non-empty string, got {safety_key!r}")
        if bootstrap not in BOOTSTRAPS:
            raise ValueError(f"bootstrap must be one of {BOOTSTRAPS}, got {bootstrap!r}")
        if policy_kwargs and "safety_threshold" in policy_kwargs:
            raise ValueError("pass safety_threshold to SafeDQN itself, not in policy_kwargs")
        # DQN's own arguments, checked as DQN would take them and then passed on to it unchanged.
        dqn_arguments: dict[str, Any] = dict(
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            target_update_interval=target_update_interval,
            exploration_fraction=exploration_fraction,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            max_grad_norm=max_grad_norm,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
        )
        check_dqn_arguments({**dqn_arguments, "policy_kwargs": policy_kwargs}, "SafeDQN")
        self.safety_key = safety_key
        self.bootstrap = bootstrap
        self.safe_exploration = check_bool(safe_exploration, "safe_exploration")
        self.robust = check_robust(robust)
        self._reset_decision_stats()
        super().__init__(
            policy,  # type: ignore[arg-type]  # DQN's takes a DQNPolicy; SafeDQNPolicy has its interface
            env,
            replay_buffer_class=replay_buffer_class,
            # The policy owns the rule (validated there); policy_kwargs is the recipe a saved file rebuilds it from.
            policy_kwargs={
                **(policy_kwargs or {}),
                "safety_threshold": safety_threshold,
                **({"robust_selection": robust_selection} if robust_selection is not None else {}),
            },
            _init_setup_model=_init_setup_model,
            **dqn_arguments,
        )

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        if not (isinstance(self.policy_class, type) and issubclass(self.policy_class, SafeDQNPolicy)):
            raise _NotASafeDQNPolicy(
                f"SafeDQN needs a SafeDQNPolicy ('MlpPolicy', 'CnnPolicy', 'MultiInputPolicy' or a subclass), "
                f"got {getattr(self.policy_class, '__name__', self.policy_class)!r}"
            )
        if self.replay_buffer_class is None:
            if isinstance(self.observation_space, spaces.Dict):
                if self.n_steps > 1:
                    raise ValueError(
                        f"n_steps={self.n_steps} needs a Box observation space: SB3's n-step buffer does not support "
                        "Dict observations"
                    )
                self.replay_buffer_class = SafetyDictReplayBuffer
            elif self.n_steps > 1:
                self.replay_buffer_class = SafetyNStepReplayBuffer
            else:
                self.replay_buffer_class = SafetyReplayBuffer
        elif not issubclass(self.replay_buffer_class, SafetyRewardStorage):
            raise ValueError(
                f"SafeDQN needs a replay buffer that stores the safety reward (SafetyReplayBuffer, SafetyNStepReplayBuffer, "
                f"SafetyDictReplayBuffer or a subclass), got {self.replay_buffer_class.__name__}"
            )
        n_step = issubclass(self.replay_buffer_class, SafetyNStepReplayBuffer)
        if n_step:  # the model's n_steps and gamma, unless the buffer's own were given (a saved model has both)
            self.replay_buffer_kwargs = {"n_steps": self.n_steps, "gamma": self.gamma, **self.replay_buffer_kwargs}
        self.replay_buffer_kwargs = {**self.replay_buffer_kwargs, "safety_key": self.safety_key}
        with warnings.catch_warnings():
            if n_step:  # SB3 warns that n_steps is ignored with a custom buffer class: here it is the n-step one
                warnings.filterwarnings("ignore", message=r"`n_steps=\d+` is ignored because a custom")
            super()._setup_model()
        self._setup_robust()

    @property
    def safety_threshold(self) -> ThresholdSpec:
        """The spec of the safety rule, which the policy owns; assigning a new one takes effect at once (validated)."""
        return self.policy.threshold_rule.spec

    @safety_threshold.setter
    def safety_threshold(self, spec: ThresholdSpec) -> None:
        self.policy.set_safety_threshold(spec)

    @property
    def robust_selection(self) -> WorstCaseSafety | None:
        """The worst-case safety rule the model acts by, or None; assign a radius, a rule or None (validated)."""
        return self.policy.robust_selection

    @robust_selection.setter
    def robust_selection(self, value: float | WorstCaseSafety | None) -> None:
        self.policy.set_robust_selection(value)

    @property
    def largest_safety_penalty(self) -> float:
        """The largest safety penalty (-safety reward) seen in training: the scale of the ``"p%"`` margins (0: none yet)."""
        return self.policy.threshold_rule.penalty_scale

    def save(self, path: str | pathlib.Path | io.BufferedIOBase, exclude: Iterable[str] | None = None,
             include: Iterable[str] | None = None) -> None:  # fmt: skip
        # The file rebuilds the policy from policy_kwargs: record the rules the policy holds now.
        self.policy_kwargs = {**self.policy_kwargs, "safety_threshold": self.safety_threshold}
        self.policy_kwargs.pop("robust_selection", None)
        if self.robust_selection is not None:
            self.policy_kwargs["robust_selection"] = self.robust_selection
        super().save(path, exclude=exclude, include=include)

    @classmethod
    def load(
        cls: type[SelfSafeDQN],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfSafeDQN:
        """SB3's ``load``; ``safety_threshold=...`` and ``robust_selection=...`` among ``kwargs`` replace the saved rules.

        :raises ValueError: when the file is not a zip archive, lacks the model's description or
            parameters, or holds another algorithm's model (a DQN, say).
        """
        threshold = kwargs.pop("safety_threshold", _UNSET)
        selection = kwargs.pop("robust_selection", _UNSET)
        _check_archive(path)
        try:
            model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except _NotASafeDQNPolicy as error:
            raise ValueError(
                f"{path!r} does not hold a SafeDQN model: {error}. A file with a DQNPolicy was saved by "
                "stable_baselines3.DQN; load it with DQN.load"
            ) from None
        model.__dict__.pop("_safety_threshold", None)  # files from before the policy owned the rule kept a copy
        if threshold is not _UNSET:
            model.safety_threshold = threshold
        if selection is not _UNSET:
            model.robust_selection = selection
        return model

    # ------------------------------------------------------------------ training
    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        # Replaces DQN.train: two TD losses, one from each part of the reward, and one optimizer step for both heads.
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        parameters = list(self.q_net.parameters())
        logged = []
        bounds = self.observation_bounds() if self.robust is not None else None
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            robust = self._robust_batch(data.observations, bounds)  # type: ignore[arg-type]
            if robust is not None:  # adversarial training trains on perturbed observations
                # Robust training covers Box observations only: the samples hold one observation tensor.
                data = cast(ReplayBufferSamples, data)._replace(observations=robust.observations)
            # With n-step returns each sample's bootstrap is discounted by gamma^k, k the steps its window holds.
            gamma = self.gamma if data.discounts is None else data.discounts
            losses = safe_td_losses(self.q_net, self.q_net_target, data, gamma, self.bootstrap)  # type: ignore[arg-type]
            loss = losses.goal_loss + losses.safety_loss
            if robust is not None and robust.loss is not None:
                loss = loss + robust.loss
            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(parameters, self.max_grad_norm)
            self.policy.optimizer.step()
            logged.append(th.stack([losses.goal_loss, losses.safety_loss, losses.safety_value]))
        self._n_updates += gradient_steps
        goal_loss, safety_loss, safety_value = np.mean(th.stack(logged).tolist(), axis=0)  # one sync for all steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/goal_loss", goal_loss)
        self.logger.record("train/safety_loss", safety_loss)
        self.logger.record("train/loss", goal_loss + safety_loss)
        self.logger.record("train/safety_value", safety_value)
        self._record_robust(bounds)

    def _store_transition(self, replay_buffer: ReplayBuffer, buffer_action: np.ndarray, new_obs: Any,
                          reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:  # fmt: skip
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        # The largest safety penalty seen so far: the scale of the "p%" margins.
        penalty = -min(replay_buffer.latest_safety_rewards.tolist())  # type: ignore[attr-defined]
        if penalty > self.policy.threshold_rule.penalty_scale:
            self.policy.observe_safety_penalty(penalty)
        normalizer = self._vec_normalize_env
        if normalizer is not None and normalizer.norm_reward:
            # The buffer divides both reward parts by this at sampling: the units the safety head learns.
            self.policy.set_safety_reward_scale(float(1.0 / np.sqrt(normalizer.ret_rms.var + normalizer.epsilon)))

    # ------------------------------------------------------------------ acting
    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Epsilon-greedy over the safety rule (deterministic: the safety rule alone), without side effects.

        Replaces DQN.predict so that with ``safe_exploration`` the random action is drawn from the
        safe set. Like DQN, one draw decides whether the whole batch explores.
        """
        if deterministic:
            return self.policy.predict(observation, state, episode_start, deterministic=True)
        actions, vectorized = self._epsilon_greedy(observation, count=False)
        return (actions.squeeze(axis=0) if not vectorized and actions.ndim else actions), state

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        # Replaces OffPolicyAlgorithm._sample_action after the warm-up: the same epsilon-greedy draw as
        # predict, and the greedy decisions are counted for rollout/safety_override_rate and
        # rollout/safety_value_mean (so that a user's predict has no side effects).
        if self.num_timesteps < learning_starts:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        actions, _ = self._epsilon_greedy(self._last_obs, count=True)  # type: ignore[arg-type]
        return actions, actions

    def _epsilon_greedy(self, observation: np.ndarray | dict[str, np.ndarray], count: bool) -> tuple[np.ndarray, bool]:
        explore = np.random.rand() < self.exploration_rate
        if explore and not self.safe_exploration:
            return self._uniform_random_actions(observation), self.policy.is_vectorized_observation(observation)
        if self.policy.training:
            self.policy.set_training_mode(False)
        obs_tensor, vectorized = self._obs_to_tensor(observation)
        with th.no_grad():
            if explore:  # safe exploration: uniform over the safe set
                safe = self.policy.safe_set(obs_tensor).cpu().numpy()
                safe[~safe.any(axis=1)] = True  # an empty safe set (fixed threshold) explores everything
                return np.array([np.random.choice(np.flatnonzero(row)) for row in safe]), vectorized
            q, values = self.q_net.stacked_q_values(obs_tensor)
            q_goal, q_safety = q.unbind(0)  # GOAL, SAFETY
            q_total = q_goal + q_safety
            actions = self.policy.select(obs_tensor, q_goal, q_safety, q_total).cpu().numpy()
            if count:  # for rollout/safety_override_rate and rollout/safety_value_mean
                greedy = q_total.argmax(dim=-1).cpu().numpy()
                self._greedy_decisions += len(actions)
                self._safety_overrides += int(np.count_nonzero(actions != greedy))
                self._safety_value_sum += float(values[SAFETY].cpu().numpy().sum())
        return actions, vectorized

    def _obs_to_tensor(self, observation: np.ndarray | dict[str, np.ndarray]) -> tuple[Any, bool]:
        """``policy.obs_to_tensor``, with a shortcut for a batch of plain (non-image) Box observations.

        That is every rollout step on such a space, and SB3's general path (a copy, the checks for
        images and dicts, a reshape) costs about as much as the network's forward pass there.
        """
        space = self.observation_space
        if (
            isinstance(observation, np.ndarray)
            and isinstance(space, spaces.Box)
            and observation.shape[1:] == space.shape
            and not is_image_space(space)
        ):
            return th.as_tensor(observation, device=self.device), True
        return self.policy.obs_to_tensor(observation)

    def _uniform_random_actions(self, observation: np.ndarray | dict[str, np.ndarray]) -> np.ndarray:
        if self.policy.is_vectorized_observation(observation):
            first = observation[next(iter(observation.keys()))] if isinstance(observation, dict) else observation
            return np.array([self.action_space.sample() for _ in range(first.shape[0])])
        return np.array(self.action_space.sample())

    def explain(self, observation: np.ndarray | dict[str, np.ndarray], temperature: float = 1.0) -> SafetyExplanation:
        """Both heads' view of one observation or a batch: Q-values, state values, threshold, safe set and choices.

        With ``robust_selection`` it also shows the worst-case rule: the bounds of Q_safety and of
        each action's margin over the ball, the worst-case safe set, and the action that rule takes.

        :param observation: as for ``predict``.
        :param temperature: of the softmax action probabilities (the paper's heat maps use 1).
        """
        self.policy.set_training_mode(False)
        obs_tensor, vectorized = self.policy.obs_to_tensor(observation)
        with th.no_grad():
            decision, values = self.policy.decide(obs_tensor)
            worst = self.policy.worst_case(obs_tensor, values)
        return build_explanation(
            values.q_goal,
            values.q_safety,
            values.goal_value,
            values.safety_value,
            decision,
            temperature,
            vectorized,
            worst,
            None if worst is None else self.robust_selection,
        )

    # ------------------------------------------------------------------ logging
    def _reset_decision_stats(self) -> None:
        self._greedy_decisions = 0
        self._safety_overrides = 0
        self._safety_value_sum = 0.0

    def dump_logs(self) -> None:
        if self._greedy_decisions:
            self.logger.record("rollout/safety_override_rate", self._safety_overrides / self._greedy_decisions)
            self.logger.record("rollout/safety_value_mean", self._safety_value_sum / self._greedy_decisions)
        super().dump_logs()
        self._reset_decision_stats()

    def learn(  # type: ignore[override]  # ResumableOffPolicy's passes on any keywords; ours takes SB3's own
        self: SelfSafeDQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "SafeDQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSafeDQN:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer``, refusing a buffer without safety rewards, or with another safety key.

        On refusal the model keeps the buffer it had. The largest safety penalty the buffer holds becomes the
        ``p%`` margins' scale if it is larger than the model's (:attr:`largest_safety_penalty`).
        """
        previous = self.replay_buffer
        try:
            super().load_replay_buffer(path, truncate_last_traj)
            if not isinstance(self.replay_buffer, SafetyRewardStorage):
                raise ValueError(
                    f"the replay buffer in {path!r} is a {type(self.replay_buffer).__name__}, which holds no safety "
                    "rewards; SafeDQN needs one saved by SafeDQN (SafetyReplayBuffer or SafetyDictReplayBuffer)"
                )
            if self.replay_buffer.safety_key != self.safety_key:
                raise ValueError(
                    f"the replay buffer in {path!r} stored info[{self.replay_buffer.safety_key!r}], "
                    f"but this model reads info[{self.safety_key!r}]"
                )
        except BaseException:
            self.replay_buffer = previous
            raise
        # The penalties the buffer holds are penalties seen in training: the "p%" margins' scale covers them
        # (a fresh model given a full buffer would otherwise count every action safe until a new penalty came).
        buffer = self.replay_buffer
        stored = buffer.safety_rewards if buffer.full else buffer.safety_rewards[: buffer.pos]
        if stored.size:
            self.policy.observe_safety_penalty(max(0.0, -float(stored.min())))


_UNSET = object()


#: The members of a saved model that ``load`` needs: its description and the policy's parameters.
ARCHIVE_MEMBERS = ("data", "policy.pth")


def _check_archive(path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """A ValueError naming the missing members of a zip archive at ``path`` (SB3 would raise an
    AssertionError for a missing description and a KeyError about the optimizer for missing parameters).

    Paths SB3 would not find, files that are not zip archives and file objects are left to SB3's own errors.
    """
    if not isinstance(path, (str, pathlib.Path)):
        return
    candidates = [pathlib.Path(path), pathlib.Path(f"{path}.zip")]  # SB3 adds the suffix where it is missing
    found = next((candidate for candidate in candidates if candidate.is_file()), None)
    if found is None or not zipfile.is_zipfile(found):
        return
    with zipfile.ZipFile(found) as archive:
        missing = [name for name in ARCHIVE_MEMBERS if name not in archive.namelist()]
    if missing:
        raise ValueError(
            f"{str(found)!r} is not a complete saved model: it lacks {missing} (a file SB3's save writes holds "
            f"{list(ARCHIVE_MEMBERS)}: the model's description and its parameters)"
        )
