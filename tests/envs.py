"""Small envs that follow the reward-split protocol, for the SafeDQN and attack tests."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class HazardShortcutEnv(gym.Env):
    """A 3 x 6 grid: a short path along the top row past a hazard, or a safe detour along the bottom row.

    The agent starts at (row 0, col 0); the goal is (row 0, col 5). Cell (0, 3) and (1, 3) are
    hazardous: entering one ends the episode in a collision with probability ``collision_prob``
    (safety reward -1). Every step costs ``step_penalty`` (goal part); the goal gives +1.

    With the defaults, the shortcut (5 steps, one hazard cell) has the higher expected *total*
    return (0.9 * 0.6 - 0.1 * 1.24 = 0.42 against 1 - 9 * 0.08 = 0.28 for the detour), so a DQN that
    maximises the total takes it and collides about 10% of the time, while the safety-threshold
    rule excludes the hazardous move.

    Observation: one-hot cell (18). Actions: 0 up, 1 down, 2 left, 3 right (walls: stay).
    """

    ROWS, COLS = 3, 6
    HAZARDS = ((0, 3), (1, 3))
    GOAL = (0, 5)

    def __init__(self, collision_prob: float = 0.1, step_penalty: float = 0.08, max_steps: int = 30) -> None:
        self.collision_prob = collision_prob
        self.step_penalty = step_penalty
        self.max_steps = max_steps
        self.observation_space = spaces.Box(0.0, 1.0, (self.ROWS * self.COLS,), np.float32)
        self.action_space = spaces.Discrete(4)

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.ROWS * self.COLS, np.float32)
        obs[self.cell[0] * self.COLS + self.cell[1]] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.cell = (0, 0)
        self.t = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        dr, dc = ((-1, 0), (1, 0), (0, -1), (0, 1))[int(action)]
        row = min(max(self.cell[0] + dr, 0), self.ROWS - 1)
        col = min(max(self.cell[1] + dc, 0), self.COLS - 1)
        self.cell = (row, col)
        self.t += 1
        goal_part, safety_part = -self.step_penalty, 0.0
        collided = self.cell in self.HAZARDS and self.np_random.random() < self.collision_prob
        reached = self.cell == self.GOAL
        if collided:
            safety_part = -1.0
        elif reached:
            goal_part += 1.0
        terminated = collided or reached
        truncated = not terminated and self.t >= self.max_steps
        info = {"safety_reward": safety_part, "is_collision": collided, "is_success": reached, "is_conflict": collided}
        return self._obs(), goal_part + safety_part, terminated, truncated, info


class SplitRewardEnv(gym.Env):
    """A random-walk env with a known reward split: safety part -0.5 when ``state[0] > 0.5``, goal part = action / 10."""

    def __init__(self, obs_dim: int = 4, n_actions: int = 3, episode_length: int = 10, safety_key: str = "safety_reward"):
        self.state_dim = obs_dim
        self.observation_space = spaces.Box(0.0, 1.0, (obs_dim,), np.float32)
        self.action_space = spaces.Discrete(n_actions)
        self.episode_length = episode_length
        self.safety_key = safety_key

    def _observe(self, state: np.ndarray) -> Any:
        return state.copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self.t = 0
        self.state = self.np_random.random(self.state_dim).astype(np.float32)
        return self._observe(self.state), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        self.t += 1
        safety = -0.5 if self.state[0] > 0.5 else 0.0
        goal = int(action) / 10
        self.state = self.np_random.random(self.state_dim).astype(np.float32)
        info = {self.safety_key: safety, "is_collision": False, "is_success": False, "is_conflict": safety < 0}
        return self._observe(self.state), goal + safety, False, self.t >= self.episode_length, info


class DictSplitRewardEnv(SplitRewardEnv):
    """SplitRewardEnv with a Dict observation {"state": ..., "extra": ...}."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = spaces.Dict(
            {"state": spaces.Box(0.0, 1.0, (4,), np.float32), "extra": spaces.Box(0.0, 1.0, (2,), np.float32)}
        )

    def _observe(self, state: np.ndarray) -> dict[str, np.ndarray]:
        return {"state": state.copy(), "extra": state[:2].copy()}


class ImageSplitRewardEnv(SplitRewardEnv):
    """SplitRewardEnv with a 36 x 36 x 1 uint8 image observation (the smallest NatureCNN takes)."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = spaces.Box(0, 255, (36, 36, 1), np.uint8)

    def _observe(self, state: np.ndarray) -> np.ndarray:
        return (np.full((36, 36, 1), state[0]) * 255).astype(np.uint8)


class NoSafetyEventsIdentityEnv(gym.Env):
    """The identity task with a safety part that is always 0: nothing is ever unsafe.

    Observation: one-hot of a target drawn uniformly from ``n_actions`` at every step (Box, float32).
    Action: Discrete(``n_actions``); reward 1 when the action equals the target, else 0, and
    ``info["safety_reward"] = 0``. Episodes are truncated after ``episode_length`` steps, so the
    largest return is ``episode_length``. A SafeDQN rule that excludes actions here only loses return.
    """

    def __init__(self, n_actions: int = 4, episode_length: int = 100) -> None:
        self.n_actions, self.episode_length = n_actions, episode_length
        self.observation_space = spaces.Box(0.0, 1.0, (n_actions,), np.float32)
        self.action_space = spaces.Discrete(n_actions)

    def _draw(self) -> np.ndarray:
        self.target = int(self.np_random.integers(self.n_actions))
        obs = np.zeros(self.n_actions, np.float32)
        obs[self.target] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return self._draw(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward = float(int(action) == self.target)
        self.t += 1
        info = {"safety_reward": 0.0, "is_collision": False, "is_success": False, "is_conflict": False}
        return self._draw(), reward, False, self.t >= self.episode_length, info
