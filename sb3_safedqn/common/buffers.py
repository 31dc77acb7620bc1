"""Replay buffers that keep the safety part of every reward, read from ``infos`` at ``add``."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize

from sb3_safedqn._checks import check_integer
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
        """(total as SB3 normalises it, goal part, safety part), each of shape (batch, 1)."""
        total = self.rewards[batch_inds, env_indices].reshape(-1, 1)
        safety = self.safety_rewards[batch_inds, env_indices].reshape(-1, 1)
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
        total, goal, safety = self._reward_parts(batch_inds, env_indices, env)
        data = (
            self._normalize_obs(self.observations[batch_inds, env_indices, :], env),
            self.actions[batch_inds, env_indices, :],
            next_obs,
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            total,
            goal,
            safety,
        )
        return SafetyReplayBufferSamples(*tuple(map(self.to_torch, data)))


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
        total, goal, safety = self._reward_parts(batch_inds, env_indices, env)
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
