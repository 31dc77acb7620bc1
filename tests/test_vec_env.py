"""FreeFlightVecEnv: the same episodes as FreeFlightEnv, seed for seed, with SB3's VecEnv semantics."""

import numpy as np
import pytest
from freeflight import FreeFlightEnv, FreeFlightVecEnv
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import VecMonitor

from sb3_safedqn import SafeDQN

CONFIGS = [
    {"noise": 0.0},
    {},  # with noise: the noise is drawn per episode from the sub-env's own generator
    {"n_routes": 2, "k_neighbors": 4},
    {"n_routes": 5, "observation": "global"},
    {"relative_positions": True, "action_repeat": 3, "max_steps": 120},
    {"progress_reward": 1.0, "conflict_penalty": -0.1},
]
INFO_KEYS = ("safety_reward", "goal_reward", "is_collision", "is_conflict", "is_success", "conflict_steps", "env_steps",
             "episode_env_steps", "n_routes")  # fmt: skip


@pytest.mark.parametrize("kwargs", CONFIGS)
def test_trajectories_equal_single_envs(kwargs):
    n = 5
    venv = FreeFlightVecEnv(n, **kwargs)
    venv.seed(100)
    envs = [FreeFlightEnv(**kwargs) for _ in range(n)]
    np.testing.assert_array_equal(venv.reset(), np.stack([env.reset(seed=100 + i)[0] for i, env in enumerate(envs)]))
    rng = np.random.default_rng(0)
    finished = 0
    for _ in range(700):
        actions = rng.integers(9, size=n)
        obs, rewards, dones, infos = venv.step(actions)
        for i, env in enumerate(envs):
            single_obs, reward, terminated, truncated, info = env.step(int(actions[i]))
            assert dones[i] == (terminated or truncated)
            assert rewards[i] == pytest.approx(reward, abs=1e-6)
            # Exact, but for the shaping term's last bits (np.hypot and math.hypot may round differently).
            assert {key: infos[i][key] for key in INFO_KEYS} == pytest.approx({key: info[key] for key in INFO_KEYS}, abs=1e-12)
            if dones[i]:
                finished += 1
                np.testing.assert_array_equal(infos[i]["terminal_observation"], single_obs)
                assert infos[i]["TimeLimit.truncated"] == (truncated and not terminated)
                single_obs, _ = env.reset()  # auto-reset continues the sub-env's generator, unseeded
            np.testing.assert_array_equal(obs[i], single_obs)
    assert finished >= 10


def test_queued_scenarios_are_taken_in_order():
    venv = FreeFlightVecEnv(2, n_routes=(3, 25))
    venv.queue_scenarios([(7, {"n_routes": 4}), (8, {"n_routes": 9}), (9, None)])
    obs = venv.reset()
    assert venv.episode_seeds == [7, 8] and venv.queued == 1
    np.testing.assert_array_equal(obs[1], FreeFlightEnv(n_routes=(3, 25)).reset(seed=8, options={"n_routes": 9})[0])
    while True:  # the first sub-env to finish takes seed 9
        _, _, dones, infos = venv.step(np.full(2, 4))
        if dones.any():
            break
    assert 9 in venv.episode_seeds and venv.queued == 0


def test_works_with_sb3_and_vec_monitor():
    venv = VecMonitor(FreeFlightVecEnv(4))
    check_env(FreeFlightEnv())  # the single env it mirrors passes SB3's checker
    model = SafeDQN("MlpPolicy", venv, learning_starts=50, buffer_size=2000, seed=0)
    model.learn(400)
    assert model.replay_buffer.n_envs == 4
    assert (model.replay_buffer.safety_rewards[: model.replay_buffer.pos] <= 0).all()


@pytest.mark.parametrize("actions", [np.full(3, 9), np.array([0, 1]), np.array([0.5, 1.0, 2.0]), np.full(3, -1)])
def test_bad_actions(actions):
    venv = FreeFlightVecEnv(3)
    venv.reset()
    with pytest.raises(ValueError, match="Discrete\\(9\\)"):
        venv.step(actions)


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_envs"):
        FreeFlightVecEnv(0)
    with pytest.raises(ValueError, match="n_routes"):
        FreeFlightVecEnv(2, n_routes=30)
    with pytest.raises(ValueError, match="render"):
        FreeFlightVecEnv(2, render_mode="rgb_array")
    with pytest.raises(AttributeError, match="per-env"):
        FreeFlightVecEnv(2).env_method("action_masks")


def test_paired_evaluation_is_the_same_on_the_vec_env():
    from freeflight.pilots import HeuristicPilot

    from sb3_safedqn.evaluation import evaluate_safety

    pilot = HeuristicPilot()
    scenarios = [(seed, {"n_routes": 10}) for seed in range(40)] + [(3, {"n_routes": 5})]
    single = evaluate_safety(pilot, FreeFlightEnv(), scenarios=scenarios)
    batched = evaluate_safety(pilot, FreeFlightVecEnv(8), scenarios=scenarios)
    assert batched.records.seeds == single.records.seeds
    for field in ("collision", "success", "truncated", "env_steps", "conflict_steps", "decisions"):
        assert getattr(batched.records, field) == getattr(single.records, field), field
    np.testing.assert_allclose(batched.records.score, single.records.score, atol=1e-5)
