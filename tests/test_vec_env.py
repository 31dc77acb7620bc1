"""FreeFlightVecEnv: SB3's VecEnv semantics, the scenario queue, get_attr and bad input.

That it plays the same episodes as FreeFlightEnv, seed for seed, is tests/test_freeflight_equality.py.
"""

import numpy as np
import pytest
from freeflight import FreeFlightEnv, FreeFlightVecEnv
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import VecMonitor

from sb3_safedqn import SafeDQN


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
    with pytest.raises(ValueError, match="n_envs"):
        FreeFlightVecEnv(True)
    with pytest.raises(ValueError, match="n_envs"):
        FreeFlightVecEnv(2.0)
    with pytest.raises(TypeError, match="unknown FreeFlight setting"):
        FreeFlightVecEnv(2, n_route=3)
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


def test_n_envs_accepts_numpy_integers():
    venv = FreeFlightVecEnv(np.int64(3))
    assert venv.num_envs == 3 and type(venv.num_envs) is int
    assert venv.reset().shape == (3, 20)


@pytest.mark.parametrize("name", ["goal_reward", "collision_penalty", "conflict_penalty", "step_penalty", "progress_reward"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), True, "1"])
def test_non_finite_or_non_numeric_reward_settings_are_refused(name, value):
    with pytest.raises(ValueError, match=name):
        FreeFlightVecEnv(2, **{name: value})
    with pytest.raises(ValueError, match=name):
        FreeFlightEnv(**{name: value})


def test_step_before_reset_raises():
    venv = FreeFlightVecEnv(2)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros(2, dtype=np.int64))


def _play(venv, envs, steps, rng):
    """Step the vec env and its single-env twins with the same actions; their observations must agree."""
    for _ in range(steps):
        actions = rng.integers(9, size=len(envs))
        obs, _, dones, infos = venv.step(actions)
        for i, env in enumerate(envs):
            single_obs, _, terminated, truncated, info = env.step(int(actions[i]))
            assert dones[i] == (terminated or truncated) and infos[i]["n_routes"] == info["n_routes"]
            if dones[i]:
                np.testing.assert_array_equal(infos[i]["terminal_observation"], single_obs)
                single_obs, _ = env.reset()
            np.testing.assert_array_equal(obs[i], single_obs)


def test_route_count_option_above_the_constructor_bound():
    venv = FreeFlightVecEnv(2, n_routes=3)
    venv.seed(40)
    venv.set_options({"n_routes": 12})
    obs = venv.reset()
    envs = [FreeFlightEnv(n_routes=3) for _ in range(2)]
    for i, env in enumerate(envs):
        single_obs, info = env.reset(seed=40 + i, options={"n_routes": 12})
        assert info["n_routes"] == 12
        np.testing.assert_array_equal(obs[i], single_obs)
    _play(venv, envs, 150, np.random.default_rng(0))
    assert [len(p) for p in venv.get_attr("intruder_positions")] == [len(env.intruder_positions) for env in envs]


def test_hand_placed_routes_above_the_constructor_bound():
    routes = [[[10.0, 40.0 + 80 * i], [790.0, 60.0 + 80 * i]] for i in range(9)]
    options = {"routes": routes, "ownship_position": [400, 400], "goal": [700, 700]}
    venv = FreeFlightVecEnv(2, n_routes=2, k_neighbors=4)
    venv.queue_scenarios([(5, options), (6, None)])
    obs = venv.reset()
    envs = [FreeFlightEnv(n_routes=2, k_neighbors=4) for _ in range(2)]
    np.testing.assert_array_equal(obs[0], envs[0].reset(seed=5, options=options)[0])
    np.testing.assert_array_equal(obs[1], envs[1].reset(seed=6)[0])
    assert len(venv.get_attr("intruder_positions", 0)[0]) == 9
    _play(venv, envs, 100, np.random.default_rng(1))


def test_get_attr_gives_each_envs_state():
    """The per-env state that FreeFlightEnv exposes, read from each sub-env (get_attr once refused it)."""
    venv = FreeFlightVecEnv(3, n_routes=(3, 25))
    venv.seed(70)
    venv.reset()
    envs = [FreeFlightEnv(n_routes=(3, 25)) for _ in range(3)]
    for i, env in enumerate(envs):
        env.reset(seed=70 + i)
    rng = np.random.default_rng(2)
    for _ in range(30):
        actions = rng.integers(9, size=3)
        _, _, dones, _ = venv.step(actions)
        for i, env in enumerate(envs):
            _, _, terminated, truncated, _ = env.step(int(actions[i]))
            assert dones[i] == (terminated or truncated)
            if dones[i]:
                env.reset()
    assert venv.get_attr("ownship_state") == [env.ownship_state for env in envs]
    assert venv.get_attr("ownship_steps") == [env.ownship_steps for env in envs]
    for name in ("intruder_positions", "goal"):
        for value, env in zip(venv.get_attr(name), envs, strict=True):
            np.testing.assert_array_equal(value, getattr(env, name))
    scenario = venv.get_attr("scenario", indices=[2])[0]
    np.testing.assert_array_equal(scenario.routes, envs[2].scenario.routes)
    assert venv.get_attr("ownship_state", indices=1) == [envs[1].ownship_state]
    assert venv.get_attr("k_neighbors") == [3, 3, 3] and venv.get_attr("n_routes_range", [0]) == [(3, 25)]
    assert venv.has_attr("ownship_state") and not venv.has_attr("trail")


def test_get_attr_errors_say_what_is_supported():
    venv = FreeFlightVecEnv(2)
    with pytest.raises(AttributeError, match="call reset"):
        venv.get_attr("ownship_state")
    venv.reset()
    with pytest.raises(AttributeError, match="per-env state .*ownship_state"):
        venv.get_attr("wind")
    with pytest.raises(AttributeError, match="does not record trails"):
        venv.get_attr("trail")
    for indices in ([2], 5, [0, -3]):
        with pytest.raises(IndexError, match="out of range for 2 envs"):
            venv.get_attr("max_steps", indices=indices)
    with pytest.raises(TypeError, match="ints"):
        venv.get_attr("max_steps", indices=[0.5])
    with pytest.raises(IndexError, match="out of range"):
        venv.env_is_wrapped(VecMonitor, indices=[3])
    assert venv.get_attr("max_steps", indices=[-1]) == [1000]
