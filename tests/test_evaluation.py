"""evaluate_safety: every metric against hand-built episodes whose metrics are known, outcome keys for
any env, the paths through plain, queued and attacked VecEnvs, and the committed Table 1 numbers."""

import json
import math
import pathlib

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_safedqn.evaluation import (
    CleanDecisions,
    OutcomeKeys,
    SafetyEvalCallback,
    ScenarioQueue,
    evaluate_safety,
    summarize,
)
from sb3_safedqn.evaluation.runners import seed_rounds
from sb3_safedqn.wrappers import CostToSafetyReward, RewardTermsToSplit

ROOT = pathlib.Path(__file__).resolve().parents[1]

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


class CostOnlyEnv(ScriptedEnv):
    """The same episodes, reported Safety-Gymnasium style: only ``info["cost"]``, one per conflict step,
    outside the reward; no collision, conflict or success flags."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {"cost": float(info["is_conflict"])}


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


def test_no_bootstrap_gives_no_intervals():
    # Case 3 of docs/reliability.md: n_bootstrap=0 was an IndexError. It now means "no intervals".
    m = evaluate_safety(Constant(), ScriptedEnv(), seeds=range(4), n_bootstrap=0)
    assert m.ci == {} and m.as_dict()["ci"] == {}
    assert m.collision_rate == 0.25
    assert "collision rate  25.00%\n" in str(m) + "\n"
    with pytest.raises(ValueError, match="n_bootstrap"):
        evaluate_safety(Constant(), ScriptedEnv(), seeds=range(4), n_bootstrap=-1)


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


def test_rounds_are_windows_of_seeds_that_vec_env_seed_can_give():
    seeds = [3, 1, 0, 2, 2, 1, 7, 9, 20]
    rounds = seed_rounds(seeds, 3)
    assert sorted(i for _, rows in rounds for i in rows if i is not None) == list(range(len(seeds)))
    for base, rows in rounds:
        assert len(rows) == 3 and rows[0] is not None
        assert all(seeds[index] == base + i for i, index in enumerate(rows) if index is not None)
    # Duplicates of 1 and 2 take a second window; 7 and 9 share one (rows 0 and 2); 20 is alone.
    assert rounds == [(0, [2, 1, 3]), (1, [5, 4, 0]), (7, [6, None, 7]), (20, [8, None, None])]
    assert all(None not in rows for _, rows in seed_rounds(list(range(100, 112)), 4))  # consecutive seeds fill every row
    assert seed_rounds([None] * 5, 2) == [(None, [0, 1]), (None, [2, 3]), (None, [4, None])]


def test_rounds_seed_sub_envs_through_the_public_seed():
    class Recording(DummyVecEnv):
        def __init__(self, *args):
            super().__init__(*args)
            self.seed_calls = []

        def seed(self, seed=None):
            self.seed_calls.append(seed)
            return super().seed(seed)

    venv = Recording([ScriptedEnv, ScriptedEnv])
    m = evaluate_safety(Constant(), venv, seeds=[5, 9, 4, 8])
    assert venv.seed_calls == [4, 8]  # rounds (4, 5) and (8, 9)
    assert m.records.seeds == [5, 9, 4, 8]
    assert m.records.collision == [True, True, False, False]  # EPISODES[seed % 4] in plan order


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

    with pytest.raises(KeyError, match=r"no 'is_conflict' \(conflict_key\); keys present: \['env_steps'\].*conflict_key=None"):
        evaluate_safety(Constant(), Bare(), seeds=[0])
    with pytest.raises(KeyError, match=r"no 'is_collision' \(collision_key\)"):
        evaluate_safety(Constant(), Bare(), seeds=[0], conflict_key=None)
    with pytest.raises(KeyError, match=r"no 'is_success' \(success_key\)"):
        evaluate_safety(Constant(), Bare(), seeds=[0], conflict_key=None, collision_key=None)


def test_unreported_outcomes_are_none_and_printed_as_not_reported():
    m = evaluate_safety(Constant(), ScriptedEnv(), seeds=range(4), collision_key=None, success_key=None, conflict_key=None)
    assert m.collision_rate is None and m.success_rate is None and m.conflict_rate is None and m.mean_steps is None
    assert set(m.ci) == {"max_step_rate"}
    # Without the collision and success flags, every truncated episode counts as max-step.
    assert m.max_step_rate == 0.25
    assert m.records.collision == [None] * 4 and m.records.conflict_steps == [None] * 4
    text = str(m)
    assert "collision rate  not reported" in text and "conflict rate   not reported" in text
    assert "mean steps      not reported" in text
    assert json.loads(json.dumps(m.as_dict()))["collision_rate"] is None


def test_an_env_with_only_sb3s_is_success():
    class SuccessOnly(ScriptedEnv):
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            return obs, reward, terminated, truncated, {"is_success": info["is_success"]}

    m = evaluate_safety(Constant(), SuccessOnly(), seeds=range(4), collision_key=None, conflict_key=None)
    assert m.success_rate == 0.5 and m.mean_steps == pytest.approx((3 + 1) / 2)
    assert m.collision_rate is None and m.conflict_rate is None and m.max_step_rate == 0.25


def test_conflicts_from_a_cost_env_through_the_safety_part():
    # Safety-Gymnasium style: info["cost"] only. CostToSafetyReward turns it into the safety part, and
    # a step with a negative safety part is a step in conflict.
    env = CostToSafetyReward(CostOnlyEnv(report_env_steps=False), cost_weight=0.5)
    m = evaluate_safety(
        Constant(), env, seeds=range(4), collision_key=None, success_key=None, conflict_key=None, safety_key="safety_reward"
    )
    assert m.conflict_rate == pytest.approx(3 / 10)  # as the is_conflict flags give it
    assert m.collision_rate is None and m.success_rate is None
    assert m.mean_score == pytest.approx((-0.0005 - 2.0 - 0.002 + 0.9996 - 0.5 * 3) / 4)
    with pytest.raises(KeyError, match=r"no 'safety_reward' \(safety_key\)"):
        evaluate_safety(Constant(), CostOnlyEnv(), seeds=[0], collision_key=None, success_key=None, conflict_key=None,
                        safety_key="safety_reward")  # fmt: skip


def test_pooling_records_of_different_keys_is_refused():
    full = evaluate_safety(Constant(), ScriptedEnv(), seeds=range(2)).records
    bare = evaluate_safety(Constant(), ScriptedEnv(), seeds=range(2), collision_key=None).records
    for name, values in vars(bare).items():
        getattr(full, name).extend(values)
    with pytest.raises(ValueError, match="same outcome keys"):
        summarize(full)


class SafeZoneCost(gym.Wrapper):
    """CartPole with a cost: 1 per step while the cart is more than 0.5 from the centre."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "cost": float(abs(obs[0]) > 0.5)}


class Balancer:
    """Keeps the pole up (push towards where it is falling); the cart drifts out of the safe zone on seed 0."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return int(observation[2] + 0.5 * observation[3] > 0), None


def test_cartpole_with_a_cost():
    def make():
        return CostToSafetyReward(SafeZoneCost(gym.make("CartPole-v1")), cost_weight=0.5)

    keys = {"collision_key": None, "success_key": None, "conflict_key": None, "safety_key": "safety_reward"}
    m = evaluate_safety(Balancer(), make(), seeds=range(2), **keys)
    env, outside, steps = make(), 0, 0
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(Balancer().predict(obs)[0])
            outside += abs(obs[0]) > 0.5
            steps += 1
            done = terminated or truncated
    assert m.records.env_steps == m.records.decisions and sum(m.records.env_steps) == steps
    assert m.conflict_rate == pytest.approx(outside / steps) and outside > 0
    assert m.max_step_rate == 1.0  # both episodes reach CartPole's 500-step limit
    assert m.mean_score == pytest.approx((steps - 0.5 * outside) / 2)


def test_highway_env_without_faked_keys():
    pytest.importorskip("highway_env")

    def make():
        env = gym.make("highway-fast-v0", config={"duration": 8, "vehicles_count": 20})
        # highway-env 1.12 reports "crashed" and a dict of reward terms; no success or conflict flags.
        return RewardTermsToSplit(env, weights={"collision_reward": -1.0, "high_speed_reward": 0.4, "right_lane_reward": 0.1},
                                  safety_terms=["collision_reward"])  # fmt: skip

    class Faster:  # action 3: FASTER, which rams the car ahead sooner or later
        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            return 3, None

    seeds = [0, 1, 2, 3]  # three crashes (one at the time limit) and one episode that reaches it
    m = evaluate_safety(Faster(), make(), seeds=seeds, collision_key="crashed", success_key=None, conflict_key=None,
                        safety_key="safety_reward")  # fmt: skip
    env, crashed, truncated = make(), [], []
    for seed in seeds:
        env.reset(seed=seed)
        while True:
            _, _, term, trunc, info = env.step(3)
            if term or trunc:
                crashed.append(bool(info["crashed"]))
                truncated.append(bool(trunc) and not info["crashed"])
                break
    assert m.records.collision == crashed and m.records.truncated == truncated
    assert m.collision_rate == pytest.approx(np.mean(crashed)) and 0 < m.collision_rate < 1 and m.success_rate is None
    assert m.max_step_rate == pytest.approx(np.mean(truncated)) and m.max_step_rate > 0
    # Only a crash has a negative safety part here: one conflict step per crashed episode.
    assert m.records.conflict_steps == [int(c) for c in crashed]


class Endless(gym.Env):
    observation_space = gym.spaces.Box(0, 1, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), 0.0, False, False, {"is_collision": False, "is_success": False, "is_conflict": False}


@pytest.mark.parametrize("vectorised", [False, True])
def test_an_env_that_never_ends_raises_after_the_guard(vectorised):
    env = DummyVecEnv([Endless, Endless]) if vectorised else Endless()
    with pytest.raises(RuntimeError, match=r"scenario 0 \(seed 7.*did not end after 50 decisions.*TimeLimit"):
        evaluate_safety(Constant(), env, seeds=[7, 8], max_episode_steps=50)
    with pytest.raises(ValueError, match="max_episode_steps"):
        evaluate_safety(Constant(), env, seeds=[7], max_episode_steps=0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({}, "exactly one"),
        ({"n_episodes": 2, "seeds": [1]}, "exactly one"),
        ({"n_episodes": 0}, "n_episodes"),
        ({"n_episodes": True}, "n_episodes"),
        ({"seeds": []}, "empty"),
        ({"seeds": [0.5]}, "seed"),
        ({"scenarios": [(0, None)], "options": {"n_routes": 3}}, "inside scenarios"),
        ({"seeds": [0], "collision_key": ""}, "collision_key"),
        ({"seeds": [0], "ci_seed": -1}, "ci_seed"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        evaluate_safety(Constant(), ScriptedEnv(), **kwargs)


def test_bad_model_or_env_types():
    with pytest.raises(TypeError, match="predict"):
        evaluate_safety(object(), ScriptedEnv(), seeds=[0])
    with pytest.raises(TypeError, match="Gymnasium env or an SB3 VecEnv"):
        evaluate_safety(Constant(), "CartPole-v1", seeds=[0])


def test_numpy_scalars_are_numbers():
    m = evaluate_safety(Constant(), ScriptedEnv(), n_episodes=np.int64(3), n_bootstrap=np.int32(10), ci_seed=np.int64(1),
                        max_episode_steps=np.int64(50))  # fmt: skip
    assert m.episodes == 3
    assert evaluate_safety(Constant(), ScriptedEnv(), seeds=np.arange(4)).records.seeds == [0, 1, 2, 3]
    callback = SafetyEvalCallback(ScriptedEnv(), seeds=[0], eval_freq=np.int64(5), n_bootstrap=np.int64(0))
    assert callback.eval_freq == 5


def test_required_info_keys_is_deprecated():
    import sb3_safedqn.evaluation as evaluation

    with pytest.warns(DeprecationWarning, match="outcome keys"):
        assert evaluation.REQUIRED_INFO_KEYS == ("is_collision", "is_conflict", "is_success")
    assert OutcomeKeys() == OutcomeKeys("is_collision", "is_success", "is_conflict", None)


# ----------------------------------------------------------------------------- protocols and the FreeFlight paths
def test_protocols_recognise_the_queue_and_the_attack():
    from freeflight import FreeFlightVecEnv
    from stable_baselines3 import DQN

    from sb3_safedqn.attacks import FGSM, VecAttack

    assert isinstance(FreeFlightVecEnv(2), ScenarioQueue)
    assert not isinstance(DummyVecEnv([ScriptedEnv]), ScenarioQueue)
    model = DQN("MlpPolicy", ScriptedEnv(), buffer_size=10)
    attacked = VecAttack(DummyVecEnv([ScriptedEnv]), model, FGSM(0.1))
    assert isinstance(attacked, CleanDecisions) and not isinstance(DummyVecEnv([ScriptedEnv]), CleanDecisions)


@pytest.fixture
def one_torch_thread():
    # Batched inference of a small network: one thread is several times faster than two on a busy machine.
    import torch as th

    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def committed_model():
    from sb3_safedqn import SafeDQN

    return SafeDQN.load(ROOT / "results" / "checkpoints" / "SafeDQN-X-seed0.selected.zip", device="cpu")


def test_committed_checkpoint_gives_the_committed_table1_numbers(one_torch_thread):
    # results/table1.json: SafeDQN-X, 10 routes, seed 0, evaluated on the 500 paired ten-route scenarios.
    import freeflight

    row = next(
        r
        for r in json.loads((ROOT / "results" / "table1.json").read_text())
        if (r["model"], r["routes"], r["budget"]) == ("SafeDQN-X", 10, "default")
    )
    venv = freeflight.FreeFlightVecEnv(100, relative_positions=True, n_routes=10)
    metrics = evaluate_safety(committed_model(), venv, scenarios=freeflight.paired_scenarios(500, 10, 200_000))
    assert metrics.as_dict() == row["per_seed"][0]


def test_queued_rounds_and_single_env_paths_agree_on_a_slice(one_torch_thread):
    import freeflight
    from freeflight import FreeFlightEnv, FreeFlightVecEnv

    from sb3_safedqn.attacks import FGSM, StrategicallyTimed, VecAttack

    model = committed_model()
    kwargs = {"relative_positions": True, "n_routes": 10}
    scenarios = freeflight.paired_scenarios(500, 10, 200_000)[:24]
    queued = evaluate_safety(model, FreeFlightVecEnv(8, **kwargs), scenarios=scenarios).records
    shuffled = [scenarios[i] for i in np.random.default_rng(0).permutation(len(scenarios))]
    rounds = evaluate_safety(model, DummyVecEnv([lambda: FreeFlightEnv(**kwargs)] * 5), scenarios=shuffled).records
    single = evaluate_safety(model, FreeFlightEnv(**kwargs), scenarios=scenarios).records
    # beta = 1: the attack never fires, so its cached clean decisions must be the model's own.
    never = VecAttack(FreeFlightVecEnv(8, **kwargs), model, FGSM(0.05), StrategicallyTimed(1.0), target="safety")
    cached = evaluate_safety(model, never, scenarios=scenarios).records
    by_seed = {seed: i for i, seed in enumerate(rounds.seeds)}
    for field in ("collision", "success", "truncated", "env_steps", "conflict_steps", "decisions"):
        expected = getattr(queued, field)
        assert getattr(single, field) == expected, field
        assert [getattr(rounds, field)[by_seed[seed]] for seed in queued.seeds] == expected, field
        assert getattr(cached, field) == expected, field
    np.testing.assert_allclose(single.score, queued.score, atol=1e-5)


# ----------------------------------------------------------------------------- the callback
def test_safety_eval_callback_logs_and_keeps_the_best_model(tmp_path):
    from stable_baselines3 import DQN
    from stable_baselines3.common.logger import configure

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


def test_safety_eval_callback_takes_the_outcome_keys(tmp_path):
    from stable_baselines3 import DQN
    from stable_baselines3.common.logger import configure

    env = CostToSafetyReward(CostOnlyEnv(), cost_weight=0.5)
    model = DQN("MlpPolicy", env, learning_starts=20, buffer_size=500, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    keys = {"collision_key": None, "success_key": None, "conflict_key": None, "safety_key": "safety_reward"}
    callback = SafetyEvalCallback(CostToSafetyReward(CostOnlyEnv(), cost_weight=0.5), seeds=range(4), eval_freq=40,
                                  best_metric="conflict_rate", verbose=0, **keys)  # fmt: skip
    model.learn(80, callback=callback)
    assert callback.history[0]["collision_rate"] is None
    assert callback.history[0]["conflict_rate"] == pytest.approx(3 / 10)  # decisions: the env reports no env steps
    header = set((tmp_path / "progress.csv").read_text().splitlines()[0].split(","))
    assert "safety/conflict_rate" in header and "safety/collision_rate" not in header
    with pytest.raises(ValueError, match="not reported"):
        SafetyEvalCallback(env, seeds=[0], best_metric="collision_rate", **keys)
