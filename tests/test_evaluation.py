"""evaluate_safety: every metric against hand-built episodes whose metrics are known."""

import math

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_safedqn.evaluation import evaluate_safety, interquartile_mean

# Each episode: its outcome and, per decision, (env steps, conflict steps, reward).
EPISODES = [
    ("success", [(5, 0, -0.0005), (5, 2, -1.0), (3, 0, 1.0)]),  # 13 env steps, 2 in conflict, score -0.0005
    ("collision", [(5, 1, -0.5), (2, 2, -1.5)]),  # 7 env steps, 3 in conflict, score -2.0
    ("truncated", [(5, 0, -0.0005)] * 4),  # 20 env steps, none in conflict
    ("success", [(4, 0, 0.9996)]),  # 4 env steps
]


class ScriptedEnv(gym.Env):
    """Plays EPISODES[seed % 4], whatever the actions."""

    observation_space = gym.spaces.Box(0, 1, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, report_env_steps=True):
        self.report_env_steps = report_env_steps

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.outcome, self.script = EPISODES[(seed or 0) % len(EPISODES)]
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        steps, conflict, reward = self.script[self.t]
        self.t += 1
        last = self.t == len(self.script)
        info = {
            "is_collision": last and self.outcome == "collision",
            "is_success": last and self.outcome == "success",
            "is_conflict": conflict > 0,
        }
        if self.report_env_steps:
            info.update(env_steps=steps, conflict_steps=conflict)
        terminated = last and self.outcome in ("success", "collision")
        truncated = last and self.outcome == "truncated"
        return np.zeros(1, np.float32), reward, terminated, truncated, info


class Constant:
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        return (np.zeros(len(obs), dtype=int) if obs.ndim == 2 else 0), None


def test_metrics_of_hand_built_episodes():
    m = evaluate_safety(Constant(), ScriptedEnv(), seeds=range(4))
    assert m.episodes == 4
    assert m.success_rate == 0.5 and m.collision_rate == 0.25 and m.max_step_rate == 0.25
    assert m.conflict_rate == pytest.approx((2 + 3) / (13 + 7 + 20 + 4))
    assert m.mean_steps == pytest.approx((13 + 4) / 2)
    assert m.mean_score == pytest.approx((-0.0005 - 2.0 - 0.002 + 0.9996) / 4)
    assert m.attack_frequency is None
    assert m.records.seeds == [0, 1, 2, 3]


def test_conflict_rate_without_env_step_reports_counts_decisions():
    m = evaluate_safety(Constant(), ScriptedEnv(report_env_steps=False), seeds=range(4))
    # decisions: 3 + 2 + 4 + 1 = 10, of which 1 + 2 are in conflict
    assert m.conflict_rate == pytest.approx(3 / 10)
    assert m.mean_steps == pytest.approx((3 + 1) / 2)


def test_confidence_intervals():
    m = evaluate_safety(Constant(), ScriptedEnv(), seeds=range(400))
    for name in ("success_rate", "collision_rate", "conflict_rate", "max_step_rate"):
        low, high = m.ci[name]
        assert low <= getattr(m, name) <= high
    # 400 Bernoulli(0.25) episodes: the 95% interval is about +-4.2 percentage points.
    low, high = m.ci["collision_rate"]
    assert 0.06 < high - low < 0.11
    again = evaluate_safety(Constant(), ScriptedEnv(), seeds=range(400))
    assert again.ci == m.ci  # the bootstrap is seeded


def test_vec_env_gives_the_same_metrics():
    single = evaluate_safety(Constant(), ScriptedEnv(), seeds=[3, 1, 0, 2, 2, 1, 7])
    venv = DummyVecEnv([ScriptedEnv, ScriptedEnv, ScriptedEnv])
    batched = evaluate_safety(Constant(), venv, seeds=[3, 1, 0, 2, 2, 1, 7])
    # DummyVecEnv keeps rewards in float32, so only the score differs, in the 7th digit.
    assert batched.mean_score == pytest.approx(single.mean_score, rel=1e-6)
    assert {**batched.as_dict(), "mean_score": 0} == {**single.as_dict(), "mean_score": 0}
    assert batched.records.seeds == single.records.seeds
    consecutive = evaluate_safety(Constant(), venv, seeds=range(8))
    assert consecutive.records.collision == evaluate_safety(Constant(), ScriptedEnv(), seeds=range(8)).records.collision


def test_attack_frequency_from_info():
    class Attacked(ScriptedEnv):
        def step(self, action):
            out = super().step(action)
            out[-1]["attack"] = {"attacked": self.t % 2 == 1, "preference": 0.5}
            return out

    m = evaluate_safety(Constant(), DummyVecEnv([Attacked]), seeds=range(4))
    # decisions 3, 2, 4, 1; attacked at odd decision indices: 2 + 1 + 2 + 1 = 6 of 10
    assert m.attack_frequency == pytest.approx(6 / 10)


def test_no_success_gives_nan_steps():
    m = evaluate_safety(Constant(), ScriptedEnv(), seeds=[1, 2])
    assert math.isnan(m.mean_steps) and m.success_rate == 0.0


def test_missing_info_keys_are_named():
    class Bare(ScriptedEnv):
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            return obs, reward, terminated, truncated, {"env_steps": 1}

    with pytest.raises(
        KeyError, match=r"missing \['is_collision', 'is_conflict', 'is_success'\].*keys present: \['env_steps'\]"
    ):
        evaluate_safety(Constant(), Bare(), seeds=[0])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({}, "exactly one"),
        ({"n_episodes": 2, "seeds": [1]}, "exactly one"),
        ({"n_episodes": 0}, "n_episodes"),
        ({"seeds": []}, "empty"),
        ({"scenarios": [(0, None)], "options": {"n_routes": 3}}, "inside scenarios"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        evaluate_safety(Constant(), ScriptedEnv(), **kwargs)


def test_interquartile_mean():
    assert interquartile_mean([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)
    assert interquartile_mean([2.0, 4.0]) == 3.0
    with pytest.raises(ValueError):
        interquartile_mean([])


def test_safety_eval_callback_logs_and_keeps_the_best_model(tmp_path):
    from stable_baselines3 import DQN
    from stable_baselines3.common.logger import configure

    from sb3_safedqn.evaluation import SafetyEvalCallback

    model = DQN("MlpPolicy", ScriptedEnv(), learning_starts=20, buffer_size=500, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = SafetyEvalCallback(
        ScriptedEnv(),
        seeds=range(4),
        eval_freq=50,
        best_metric="mean_score",
        best_model_save_path=str(tmp_path / "best"),
        verbose=0,
    )
    model.learn(200, callback=callback)
    assert len(callback.history) == 4 and callback.history[0]["timesteps"] == 50
    assert callback.best_value == pytest.approx(callback.history[0]["mean_score"])
    assert (tmp_path / "best" / "best_model.zip").exists()
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"safety/collision_rate", "safety/conflict_rate", "safety/success_rate"} <= set(header)
    with pytest.raises(ValueError, match="best_metric"):
        SafetyEvalCallback(ScriptedEnv(), seeds=[0], best_metric="speed")
