"""Replay buffers that keep the safety part of every reward, read from ``infos`` at ``add``."""

from __future__ import annotations

from typing import Any, NamedTuple, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize

from sb3_safedqn._checks import check_integer, check_real
from sb3_safedqn.common.safety import check_stored_rewards, extract_safety_rewards


class SafetyReplayBufferSamples(NamedTuple):
    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor  # the total, as SB3's ReplayBuffer returns it (VecNormalize-scaled and clipped)
    goal_rewards: th.Tensor  # total - safety part
    safety_rewards: th.Tensor
    discounts: th.Tensor | None = None


class SafetyDictReplayBufferSamples(NamedTuple):
    observations: TensorDict
    actions: th.Tensor
    next_observations: TensorDict
    dones: th.Tensor
    rewards: th.Tensor
    goal_rewards: th.Tensor
    safety_rewards: th.Tensor
    discounts: th.Tensor | None = None


class SafetyRewardStorage:
    """What both safety buffers add to SB3's: a ``safety_rewards`` array beside ``rewards``.

    ``add`` reads ``infos[i][safety_key]`` for every env and raises
    :class:`~sb3_safedqn.common.safety.SafetyRewardError` before storing anything when it is
    missing, not a finite number, positive, or beyond float32's range; a total reward (or goal part)
    that float32 would store as inf or NaN raises a ``ValueError``. ``latest_safety_rewards`` holds
    the safety parts of the last ``add``. At sampling, ``goal = total - safety``. Under ``VecNormalize(norm_reward=True)``
    both parts are divided by the same return standard deviation, so they still add up to the
    scaled total; they are not clipped (clipping each part would break the sum).
    """

    safety_key: str
    safety_rewards: np.ndarray
    latest_safety_rewards: np.ndarray
    rewards: np.ndarray
    n_envs: int
    buffer_size: int
    pos: int

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        safety_key: str = "safety_reward",
    ) -> None:
        if not isinstance(safety_key, str) or not safety_key:
            raise ValueError(f"safety_key must be a non-empty string, got {safety_key!r}")
        check_integer(buffer_size, "buffer_size", minimum=1)  # SB3's buffer would quietly hold one transition
        # The SB3 buffer this is mixed into (ReplayBuffer or DictReplayBuffer) comes next in the MRO.
        super().__init__(  # type: ignore[call-arg]
            buffer_size, observation_space, action_space, device, n_envs, optimize_memory_usage, handle_timeout_termination
        )
        self.safety_key = safety_key
        self.safety_rewards = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.latest_safety_rewards = np.zeros(self.n_envs, dtype=np.float32)

    def add(
        self, obs: Any, next_obs: Any, action: np.ndarray, reward: np.ndarray, done: np.ndarray, infos: list[dict[str, Any]]
    ) -> None:
        # First: a bad info or reward raises before anything is stored.
        safety = extract_safety_rewards(infos, self.safety_key, self.n_envs)
        check_stored_rewards(reward, safety)
        self.safety_rewards[self.pos] = safety
        self.latest_safety_rewards = safety
        super().add(obs, next_obs, action, reward, done, infos)  # type: ignore[misc]

    def _reward_parts(
        self, batch_inds: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(total as SB3 normalises it, goal part, safety part) at ``(batch_inds, env_indices)``; arrays of
        indices of any shape give arrays of that shape (one per transition: (batch, 1); a window: (batch, n))."""
        total = self.rewards[batch_inds, env_indices]
        safety = self.safety_rewards[batch_inds, env_indices]
        goal = total - safety
        normalized_total = ReplayBuffer._normalize_reward(total, env)
        if env is not None and env.norm_reward:
            scale = 1.0 / np.sqrt(env.ret_rms.var + env.epsilon)
            goal, safety = (goal * scale).astype(np.float32), (safety * scale).astype(np.float32)
        return normalized_total, goal, safety


class SafetyReplayBuffer(SafetyRewardStorage, ReplayBuffer):
    """SB3's :class:`~stable_baselines3.common.buffers.ReplayBuffer`, plus the safety reward.

    It supports ``n_envs > 1``, ``optimize_memory_usage``, ``handle_timeout_termination``,
    ``extend`` and pickling through ``save_replay_buffer``/``load_replay_buffer``.

    :param safety_key: the ``info`` key holding the safety part of the reward.
    """

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> SafetyReplayBufferSamples:  # type: ignore[override]
        # Rewrites ReplayBuffer._get_samples: it draws its env indices internally, and the safety
        # rewards must be read at the same (index, env) pairs. The rest follows SB3 line for line.
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        if self.optimize_memory_usage:
            next_obs = self._normalize_obs(self.observations[(batch_inds + 1) % self.buffer_size, env_indices, :], env)
        else:
            next_obs = self._normalize_obs(self.next_observations[batch_inds, env_indices, :], env)
        total, goal, safety = self._reward_parts(batch_inds[:, None], env_indices[:, None], env)
        data = (
            self._normalize_obs(self.observations[batch_inds, env_indices, :], env),
            self.actions[batch_inds, env_indices, :],
            next_obs,
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            total,
            goal,
            safety,
        )
        # Not a dict buffer: the normalised observations are arrays.
        return SafetyReplayBufferSamples(*tuple(map(self.to_torch, cast("tuple[np.ndarray, ...]", data))))


class SafetyDictReplayBuffer(SafetyRewardStorage, DictReplayBuffer):
    """SB3's :class:`~stable_baselines3.common.buffers.DictReplayBuffer`, plus the safety reward.

    :param safety_key: the ``info`` key holding the safety part of the reward.
    """

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> SafetyDictReplayBufferSamples:  # type: ignore[override]
        # Rewrites DictReplayBuffer._get_samples for the same reason as SafetyReplayBuffer._get_samples.
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        obs_ = self._normalize_obs({key: obs[batch_inds, env_indices, :] for key, obs in self.observations.items()}, env)
        next_obs_ = self._normalize_obs(
            {key: obs[batch_inds, env_indices, :] for key, obs in self.next_observations.items()}, env
        )
        assert isinstance(obs_, dict) and isinstance(next_obs_, dict)
        total, goal, safety = self._reward_parts(batch_inds[:, None], env_indices[:, None], env)
        return SafetyDictReplayBufferSamples(
            observations={key: self.to_torch(obs) for key, obs in obs_.items()},
            actions=self.to_torch(self.actions[batch_inds, env_indices]),
            next_observations={key: self.to_torch(obs) for key, obs in next_obs_.items()},
            dones=self.to_torch(self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(
                -1, 1
            ),
            rewards=self.to_torch(total),
            goal_rewards=self.to_torch(goal),
            safety_rewards=self.to_torch(safety),
        )


class SafetyNStepReplayBuffer(SafetyRewardStorage, NStepReplayBuffer):
    """SB3's :class:`~stable_baselines3.common.buffers.NStepReplayBuffer`, plus the safety reward: the
    n-step returns of the goal part and of the safety part, each summed on its own.

    For a transition at step t, the window is steps t .. t + k - 1, where k is ``n_steps`` or less: it
    ends at the first step whose episode terminated or was truncated (and before the buffer's write
    position), as in SB3. Each part's return is sum_i gamma^i r_{t+i} over the window, the total's is
    their sum (VecNormalize-scaled and clipped per step, as SB3 scales it), ``next_observations`` is
    the observation after the window, ``dones`` is 1 only where the window ends in a termination, and
    ``discounts`` is gamma^k, by which both heads' bootstrap values at s_{t+k} are discounted.

    :param n_steps: the longest window (>= 1).
    :param gamma: the discount factor.
    :param safety_key: the ``info`` key holding the safety part of the reward.
    """

    def __init__(self, *args: Any, n_steps: int = 3, gamma: float = 0.99, safety_key: str = "safety_reward",
                 **kwargs: Any) -> None:  # fmt: skip
        # args holds at most SafetyRewardStorage's seven parameters before safety_key.
        super().__init__(*args, safety_key=safety_key, **kwargs)  # type: ignore[misc]
        self.n_steps = check_integer(n_steps, "n_steps", minimum=1)
        self.gamma = check_real(gamma, "gamma", 0.0, 1.0, meaning="the discount factor")

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> SafetyReplayBufferSamples:  # type: ignore[override]
        # Rewrites NStepReplayBuffer._get_samples (SB3 2.x) for two reward parts: the same windows, masks and
        # discounts, line for line, with the goal and safety returns summed beside the total's.
        env_indices = np.random.randint(0, self.n_envs, size=batch_inds.shape)
        # The write position's step may belong to an episode that is still running: end windows there.
        last_valid_index = self.pos - 1
        original_timeout_values = self.timeouts[last_valid_index].copy()
        self.timeouts[last_valid_index] = np.logical_or(original_timeout_values, np.logical_not(self.dones[last_valid_index]))
        try:
            indices = (batch_inds[:, None] + np.arange(self.n_steps)[None, :]) % self.buffer_size  # (batch, n)
            columns = env_indices[:, None]
            ended = np.logical_or(self.dones[indices, columns], self.timeouts[indices, columns])
            end = np.where(ended.any(axis=1), ended.argmax(axis=1), self.n_steps - 1)  # last step of each window
            mask = np.arange(self.n_steps)[None, :] <= end[:, None]
            weights = (self.gamma ** np.arange(self.n_steps, dtype=np.float32))[None, :] * mask
            total, goal, safety = (
                (part * weights).sum(axis=1, keepdims=True).astype(np.float32)
                for part in self._reward_parts(indices, columns, env)
            )
            discounts = (self.gamma ** mask.sum(axis=1, keepdims=True)).astype(np.float32)
            last = (batch_inds + end) % self.buffer_size
            next_obs = self._normalize_obs(self.next_observations[last, env_indices], env)
            dones = (self.dones[last, env_indices] * (1.0 - self.timeouts[last, env_indices]))[:, None].astype(np.float32)
        finally:
            self.timeouts[last_valid_index] = original_timeout_values
        obs = self._normalize_obs(self.observations[batch_inds, env_indices], env)
        data = (obs, self.actions[batch_inds, env_indices], next_obs, dones, total, goal, safety, discounts)
        # Not a dict buffer: the normalised observations are arrays.
        return SafetyReplayBufferSamples(*tuple(map(self.to_torch, cast("tuple[np.ndarray, ...]", data))))
