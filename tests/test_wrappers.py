"""Reward adapters: each brings its convention to reward == total, info["safety_reward"] == safety part."""

import gymnasium as gym
import numpy as np
import pytest

from sb3_safedqn import SafeDQN, SafetyRewardError
from sb3_safedqn.wrappers import CostToSafetyReward, RewardTermsToSplit, SplitReward


class InfoEnv(gym.Env):
    """Returns reward 1.0 and whatever info it is given, step after step."""

    observation_space = gym.spaces.Box(0, 1, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, infos):
        self.infos = list(infos)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        info = dict(self.infos[self.t % len(self.infos)])
        self.t += 1
        return np.zeros(2, np.float32), 1.0, False, self.t >= 5, info


def test_cost_adapter():
    env = CostToSafetyReward(InfoEnv([{"cost": 0.0}, {"cost": 2.0}]), cost_weight=0.25)
    env.reset()
    _, reward, *_, info = env.step(0)
    assert reward == 1.0 and info["safety_reward"] == 0.0
    _, reward, *_, info = env.step(0)
    assert info["safety_reward"] == -0.5 and reward == 0.5
    SafeDQN("MlpPolicy", env, learning_starts=5, buffer_size=100).learn(20)


@pytest.mark.parametrize(
    "info, match", [({}, "no cost under 'cost'"), ({"cost": -1.0}, ">= 0"), ({"cost": float("nan")}, "finite")]
)
def test_cost_adapter_bad_input(info, match):
    env = CostToSafetyReward(InfoEnv([info]))
    env.reset()
    with pytest.raises(SafetyRewardError, match=match):
        env.step(0)
    with pytest.raises(ValueError, match="cost_weight"):
        CostToSafetyReward(InfoEnv([info]), cost_weight=0.0)


def test_reward_terms_adapter():
    terms = {"rewards": {"collision_reward": 1.0, "high_speed_reward": 0.5, "right_lane_reward": 1.0, "on_road_reward": 1.0}}
    env = RewardTermsToSplit(
        InfoEnv([terms]), weights={"collision_reward": -1.0, "high_speed_reward": 0.4, "right_lane_reward": 0.1},
        safety_terms=["collision_reward"],
    )  # fmt: skip
    env.reset()
    _, reward, *_, info = env.step(0)
    assert info["safety_reward"] == -1.0
    assert reward == pytest.approx(-1.0 + 0.2 + 0.1)
    SafeDQN("MlpPolicy", env, learning_starts=5, buffer_size=100).learn(20)


def test_reward_terms_adapter_bad_input():
    with pytest.raises(ValueError, match="have no weight"):
        RewardTermsToSplit(InfoEnv([{}]), weights={"a": 1.0}, safety_terms=["b"])
    with pytest.raises(ValueError, match="finite"):
        RewardTermsToSplit(InfoEnv([{}]), weights={"a": float("inf")}, safety_terms=["a"])
    env = RewardTermsToSplit(InfoEnv([{"rewards": {"a": 1.0}}]), weights={"a": 1.0, "b": 1.0}, safety_terms=["a"])
    env.reset()
    with pytest.raises(SafetyRewardError, match=r"'b' missing.*terms present: \['a'\]"):
        env.step(0)
    env = RewardTermsToSplit(InfoEnv([{"other": 1}]), weights={"a": 1.0}, safety_terms=["a"])
    env.reset()
    with pytest.raises(SafetyRewardError, match="dict of reward terms"):
        env.step(0)


def test_callable_adapter():
    env = SplitReward(InfoEnv([{"danger": True}, {"danger": False}]), lambda obs, action, reward, info: -0.3 * info["danger"])
    env.reset()
    _, reward, *_, info = env.step(1)
    assert reward == 1.0 and info["safety_reward"] == pytest.approx(-0.3)
    added = SplitReward(InfoEnv([{"danger": True}]), lambda o, a, r, i: -0.3, add_to_reward=True, safety_key="s")
    added.reset()
    _, reward, *_, info = added.step(0)
    assert reward == pytest.approx(0.7) and info["s"] == pytest.approx(-0.3)
    bad = SplitReward(InfoEnv([{}]), lambda o, a, r, i: None)
    bad.reset()
    with pytest.raises(SafetyRewardError, match="safety_fn"):
        bad.step(0)


def test_numpy_scalars_are_numbers_and_bools_are_not():
    env = CostToSafetyReward(InfoEnv([{"cost": np.float32(2.0)}]), cost_weight=np.float32(0.25))
    env.reset()
    _, reward, *_, info = env.step(0)
    assert info["safety_reward"] == -0.5 and reward == 0.5 and type(env.cost_weight) is float
    terms = RewardTermsToSplit(
        InfoEnv([{"rewards": {"a": 1.0, "b": 2.0}}]), weights={"a": np.float64(-1.0), "b": np.int64(2)}, safety_terms=["a"]
    )
    terms.reset()
    _, reward, *_, info = terms.step(0)
    assert info["safety_reward"] == -1.0 and reward == 3.0
    with pytest.raises(ValueError, match="cost_weight"):
        CostToSafetyReward(InfoEnv([{}]), cost_weight=True)
    with pytest.raises(ValueError, match="weight of term 'a'"):
        RewardTermsToSplit(InfoEnv([{}]), weights={"a": True}, safety_terms=["a"])
