"""Reward adapters: each brings its convention to reward == total, info["safety_reward"] == safety part."""

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_safedqn import SafeDQN, SafetyRewardError
from sb3_safedqn.wrappers import CostToSafetyReward, RewardTermsToSplit, SplitReward
from tests.profiles import examples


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


# ----------------------------------------------------------------------------- fuzz: reward == goal part + safety part
class OneStepEnv(gym.Env):
    """One step with the given reward and info."""

    observation_space = gym.spaces.Box(0, 1, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, reward, info):
        self.reward, self.info = reward, info

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), self.reward, False, True, dict(self.info)


def stepped(env):
    env.reset(seed=0)
    _, reward, _, _, info = env.step(0)
    return reward, info


def close(a, b, *scale):
    # Sums of up to a handful of terms of magnitude <= 1e3: a few ulps of the largest.
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9 * max([1.0, *map(abs, scale)]))


finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=examples(100), deadline=None)
@given(reward=finite, cost=st.floats(0, 1e3), weight=st.floats(1e-3, 1e2))
def test_cost_adapter_keeps_reward_the_sum_of_its_parts(reward, cost, weight):
    total, info = stepped(CostToSafetyReward(OneStepEnv(reward, {"cost": cost}), cost_weight=weight))
    safety = info["safety_reward"]
    assert safety == -weight * cost and safety <= 0
    assert close(total - safety, reward, reward, safety)  # the goal part is the env's own reward
    assert total == reward + safety


@settings(max_examples=examples(100), deadline=None)
@given(
    terms=st.dictionaries(st.sampled_from("abcdef"), finite, min_size=1),
    weights=st.lists(st.floats(-10, 10, allow_nan=False), min_size=6, max_size=6),
    data=st.data(),
)
def test_terms_adapter_keeps_reward_the_sum_of_its_parts(terms, weights, data):
    names = sorted(terms)
    weighted = data.draw(st.lists(st.sampled_from(names), min_size=1, unique=True))
    safety_terms = data.draw(st.lists(st.sampled_from(weighted), min_size=1, unique=True))
    term_weights = {name: weights[i] for i, name in enumerate(weighted)}
    env = RewardTermsToSplit(OneStepEnv(0.0, {"rewards": terms}), weights=term_weights, safety_terms=safety_terms)
    goal = sum(term_weights[name] * terms[name] for name in weighted if name not in safety_terms)
    safety = sum(term_weights[name] * terms[name] for name in weighted if name in safety_terms)
    if safety > 0:  # not a penalty: refused, not stored
        with pytest.raises(SafetyRewardError, match="must be <= 0"):
            stepped(env)
        return
    total, info = stepped(env)
    parts = [term_weights[name] * terms[name] for name in weighted]
    assert close(info["safety_reward"], safety, *parts)
    assert close(total - info["safety_reward"], goal, *parts)


@settings(max_examples=examples(100), deadline=None)
@given(reward=finite, safety=finite, add_to_reward=st.booleans())
def test_callable_adapter_keeps_reward_the_sum_of_its_parts(reward, safety, add_to_reward):
    env = SplitReward(OneStepEnv(reward, {}), lambda o, a, r, i: safety, add_to_reward=add_to_reward)
    if safety > 0:
        with pytest.raises(SafetyRewardError, match="safety_fn's result is .* must be <= 0"):
            stepped(env)
        return
    total, info = stepped(env)
    assert info["safety_reward"] == safety
    goal = total - safety
    # add_to_reward: the env's reward is the goal part; otherwise it is already the total.
    assert close(goal, reward if add_to_reward else reward - safety, reward, safety)
    assert total == (reward + safety if add_to_reward else reward)
