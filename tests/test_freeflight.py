"""FreeFlightEnv: spaces, seeding, the reward-split protocol, hand-placed events, truncation and bad input."""

import math

import freeflight
import gymnasium as gym
import numpy as np
import pytest
from freeflight import FreeFlightEnv
from freeflight import scenario as sc
from gymnasium.utils.env_checker import check_env as gym_check_env
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from tests.profiles import examples

KEEP = 4  # keep speed, keep heading


def quiet_env(**kwargs) -> FreeFlightEnv:
    """A noise-free env with one step per decision, so hand-placed scenarios play out exactly."""
    kwargs.setdefault("noise", 0.0)
    kwargs.setdefault("action_repeat", 1)
    return FreeFlightEnv(**kwargs)


# A single route along the bottom edge, far from the middle of the airspace.
FAR_ROUTE = [[[10.0, 10.0], [790.0, 10.0]]]


def test_registered_env_passes_checkers():
    env = gym.make("freeflight/FreeFlight-v0")
    assert env.observation_space.shape == (20,)
    assert env.action_space == gym.spaces.Discrete(9)
    sb3_check_env(env.unwrapped, warn=True)
    gym_check_env(env.unwrapped)


@pytest.mark.parametrize("k", [1, 3, 5])
def test_knn_shape(k):
    env = FreeFlightEnv(k_neighbors=k)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4 * k + 8,) == env.observation_space.shape
    assert obs.dtype == np.float32


@pytest.mark.parametrize("n", [1, 5, 10, 25])
def test_global_shape(n):
    env = FreeFlightEnv(n_routes=n, observation="global")
    obs, info = env.reset(seed=0)
    assert obs.shape == (4 * n + 8,)
    assert info["n_routes"] == n
    # Global lists intruders in route order: the first block is route 0's intruder.
    np.testing.assert_allclose(obs[:2] * sc.AIRSPACE_SIZE, env.intruder_positions[0], rtol=1e-5)


def test_knn_sorted_by_distance_and_padded():
    env = quiet_env(n_routes=2, k_neighbors=4)
    obs, _ = env.reset(seed=3)
    own = obs[16:18]
    blocks = obs[:16].reshape(4, 4)
    distances = np.hypot(*(blocks[:, :2] - own).T)
    assert np.all(np.diff(distances) >= -1e-6)
    np.testing.assert_array_equal(blocks[2], blocks[1])  # padding repeats the farthest intruder
    np.testing.assert_array_equal(blocks[3], blocks[1])


def test_relative_positions_bounds():
    env = FreeFlightEnv(relative_positions=True)
    assert env.observation_space.low[0] == -1.0 and env.observation_space.low[2] == 0.0
    obs, _ = env.reset(seed=0)
    own = obs[12:14]
    nearest = np.argmin(np.hypot(*(env.intruder_positions - [env.ownship_state["x"], env.ownship_state["y"]]).T))
    np.testing.assert_allclose(obs[:2] + own, env.intruder_positions[nearest] / 800, atol=1e-5)


def run_episode(env, seed, options=None, policy_seed=0):
    rng = np.random.default_rng(policy_seed)
    obs, info = env.reset(seed=seed, options=options)
    trajectory = [obs]
    rewards = []
    while True:
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(9)))
        trajectory.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            return np.array(trajectory), np.array(rewards), info


@pytest.mark.parametrize("n_routes", [3, 10, 25])
def test_same_seed_same_trajectory(n_routes):
    first = run_episode(FreeFlightEnv(n_routes=n_routes), seed=42)
    # Another env, with history: the seed alone decides the scenario and its noise.
    env = FreeFlightEnv(n_routes=n_routes)
    run_episode(env, seed=7)
    second = run_episode(env, seed=42)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])
    other = run_episode(FreeFlightEnv(n_routes=n_routes), seed=43)
    assert not np.array_equal(first[0][0], other[0][0])


def test_reset_option_sets_route_count_for_one_episode():
    env = FreeFlightEnv(n_routes=(3, 25))
    _, info = env.reset(seed=0, options={"n_routes": 7})
    assert info["n_routes"] == 7 and len(env.intruder_positions) == 7
    counts = {env.reset(seed=s)[1]["n_routes"] for s in range(60)}
    assert min(counts) >= 3 and max(counts) <= 25 and len(counts) > 10


def test_goal_reached():
    env = quiet_env()
    env.reset(
        seed=0, options={"routes": FAR_ROUTE, "ownship_position": [400, 400], "ownship_heading": 0.0, "goal": [420, 400]}
    )
    obs, reward, terminated, truncated, info = env.step(KEEP)
    assert terminated and not truncated and info["is_success"] and not info["is_collision"]
    assert reward == pytest.approx(1.0) and info["goal_reward"] == pytest.approx(1.0) and info["safety_reward"] == 0.0
    assert reward == info["goal_reward"] + info["safety_reward"]


def test_collision_terminates():
    env = quiet_env()
    # The intruder flies west along y=400 straight at the ownship, which flies east.
    env.reset(
        seed=0,
        options={
            "routes": [[[790, 400], [10, 400]]],
            "intruder_positions": [[406, 400]],
            "ownship_position": [400, 400],
            "ownship_heading": 0.0,
            "goal": [700, 700],
        },
    )
    _, reward, terminated, truncated, info = env.step(KEEP)
    assert terminated and not truncated and info["is_collision"] and not info["is_success"]
    assert reward == pytest.approx(-1.0) and info["safety_reward"] == pytest.approx(-1.0) and info["goal_reward"] == 0.0
    assert info["intruder_distance"] < sc.NMAC_DISTANCE


def test_conflict_is_penalised_every_step():
    # An intruder 10 px beside the ownship, flying the same way at the same speed: in conflict on every step.
    env = FreeFlightEnv(noise=0.0, action_repeat=5)
    env.reset(
        seed=0,
        options={
            "routes": [[[10, 410], [790, 410]]],
            "intruder_positions": [[100, 410]],
            "ownship_position": [100, 400],
            "ownship_heading": 0.0,
            "ownship_speed": sc.INTRUDER_SPEED,
            "goal": [700, 700],
        },
    )
    for _ in range(3):
        _, reward, terminated, truncated, info = env.step(KEEP)
        assert not terminated and not truncated
        assert info["is_conflict"] and info["conflict_steps"] == 5 and info["env_steps"] == 5
        assert reward == pytest.approx(5 * -0.5) and info["safety_reward"] == pytest.approx(-2.5)
        assert info["goal_reward"] == 0.0
        assert info["intruder_distance"] == pytest.approx(10.0)


def test_plain_step():
    env = FreeFlightEnv(noise=0.0, action_repeat=5)
    env.reset(
        seed=0, options={"routes": FAR_ROUTE, "ownship_position": [400, 400], "ownship_heading": 0.0, "goal": [100, 700]}
    )
    _, reward, terminated, truncated, info = env.step(KEEP)
    assert not (terminated or truncated or info["is_conflict"])
    assert reward == pytest.approx(5 * -0.0001) and info["goal_reward"] == pytest.approx(-0.0005)
    assert info["safety_reward"] == 0.0 and info["conflict_steps"] == 0


def test_custom_reward_values():
    env = quiet_env(goal_reward=10.0, collision_penalty=-3.0, conflict_penalty=-0.25, step_penalty=-0.01)
    env.reset(
        seed=0, options={"routes": FAR_ROUTE, "ownship_position": [400, 400], "ownship_heading": 0.0, "goal": [420, 400]}
    )
    assert env.step(KEEP)[1] == pytest.approx(10.0)


def test_truncation_at_max_steps():
    env = FreeFlightEnv(noise=0.0, action_repeat=3, max_steps=10)
    env.reset(
        seed=0, options={"routes": FAR_ROUTE, "ownship_position": [400, 400], "ownship_heading": 0.0, "goal": [100, 700]}
    )
    for expected_steps in (3, 3, 3):
        _, _, terminated, truncated, info = env.step(KEEP)
        assert not terminated and not truncated and info["env_steps"] == expected_steps
    _, _, terminated, truncated, info = env.step(KEEP)
    assert truncated and not terminated
    assert info["env_steps"] == 1 and info["episode_env_steps"] == 10
    with pytest.raises(RuntimeError, match="reset"):
        env.step(KEEP)


def test_registered_episode_ends_by_1000_env_steps():
    env = gym.make("freeflight/FreeFlight-v0")
    _, _, info = run_episode(env, seed=5, options={"n_routes": 3})
    assert info["episode_env_steps"] <= 1000


def test_all_four_corners_occur():
    env = FreeFlightEnv()
    corners = set()
    for seed in range(40):
        env.reset(seed=seed)
        corners.add(env.scenario.corner)
        heading = env.ownship_state["heading"]
        to_centre = math.atan2(400 - env.ownship_state["y"], 400 - env.ownship_state["x"]) % (2 * math.pi)
        assert heading == pytest.approx(to_centre)
    assert corners == {0, 1, 2, 3}


def test_noise_is_zero_mean():
    env = FreeFlightEnv()
    all_noise = []
    for s in range(50):
        env.reset(seed=s)
        all_noise.append(env.scenario.noise)
    all_noise = np.concatenate(all_noise)
    # 50,000 draws: the mean heading noise is 0 to within 4 standard errors (the reference drifted +2 deg/step).
    assert abs(all_noise[:, 1].mean()) < 4 * sc.HEADING_SIGMA / math.sqrt(len(all_noise))
    assert all_noise[:, 1].std() == pytest.approx(sc.HEADING_SIGMA, rel=0.02)
    assert all_noise[:, 0].std() == pytest.approx(sc.SPEED_SIGMA, rel=0.02)


def test_intruder_reenters_at_route_start():
    env = quiet_env()
    route = [[[100, 400], [700, 400]]]
    env.reset(
        seed=0,
        options={"routes": route, "intruder_positions": [[799, 400]], "ownship_position": [400, 100], "goal": [400, 50]},
    )
    env.step(KEEP)
    np.testing.assert_allclose(env.intruder_positions[0], [100, 400])
    env.step(KEEP)
    np.testing.assert_allclose(env.intruder_positions[0], [100 + sc.INTRUDER_SPEED, 400])


def test_heading_wraps():
    env = quiet_env()
    env.reset(seed=0, options={"routes": FAR_ROUTE, "ownship_position": [400, 400], "ownship_heading": 2 * math.pi - 0.01})
    for _ in range(80):  # turn left through 0 and on round
        obs, *_ = env.step(3 * 1 + 0)
        assert env.observation_space.contains(obs)
        assert 0.0 <= obs[-3] <= 1.0


def test_ownship_stays_inside_airspace():
    env = quiet_env()
    env.reset(
        seed=0, options={"routes": FAR_ROUTE, "ownship_position": [790, 400], "ownship_heading": 0.0, "goal": [100, 700]}
    )
    for _ in range(20):
        obs, *_ = env.step(8 - 1)  # accelerate, keep heading: into the wall
        assert env.observation_space.contains(obs)
    assert env.ownship_state["x"] == sc.AIRSPACE_SIZE


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_routes": 0}, "n_routes"),
        ({"n_routes": 26}, "n_routes"),
        ({"n_routes": (5, 3)}, "low <= high"),
        ({"n_routes": (0, 3)}, "n_routes"),
        ({"n_routes": 2.5}, "n_routes"),
        ({"n_routes": True}, "n_routes"),
        ({"n_routes": "ten"}, "n_routes"),
        ({"k_neighbors": 0}, "k_neighbors"),
        ({"k_neighbors": 2.0}, "k_neighbors"),
        ({"observation": "image"}, "observation"),
        ({"observation": "global", "n_routes": (3, 25)}, "fixed int n_routes"),
        ({"action_repeat": 0}, "action_repeat"),
        ({"max_steps": -1}, "max_steps"),
        ({"noise": -1.0}, "noise"),
        ({"conflict_penalty": 0.5}, "conflict_penalty"),
        ({"goal_reward": float("nan")}, "goal_reward"),
        ({"progress_reward": float("nan")}, "progress_reward"),
        ({"progress_reward": float("inf")}, "progress_reward"),
        ({"step_penalty": True}, "step_penalty"),
        ({"noise": True}, "noise"),
        ({"noise": float("nan")}, "noise"),
        ({"route_seed": 1.5}, "route_seed"),
        ({"relative_positions": "no"}, "relative_positions"),
        ({"random_routes": 1}, "random_routes"),
        ({"render_mode": "ascii"}, "render_mode"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FreeFlightEnv(**kwargs)


def test_numpy_settings_are_accepted():
    env = FreeFlightEnv(n_routes=np.int64(4), k_neighbors=np.int32(2), noise=np.float32(0.5), progress_reward=np.float64(1))
    assert env.n_routes_range == (4, 4) and env.k_neighbors == 2 and env.noise == 0.5
    assert type(env.noise) is float and type(env.progress_reward) is float


def test_settings_are_read_only():
    env = FreeFlightEnv(noise=0.0)
    with pytest.raises(AttributeError, match="fixed at construction"):
        env.noise = 1.0
    assert env.noise == env.settings.noise == 0.0


def test_state_before_reset_is_a_clear_error():
    env = FreeFlightEnv()
    assert env.scenario is None and env.trail == [] and env.ownship_steps == 0
    for name in ("ownship_state", "intruder_positions", "goal"):
        with pytest.raises(AttributeError, match="call reset"):
            getattr(env, name)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(KEEP)


def test_env_survives_pickle_and_deepcopy():
    """A copy plays on exactly as the original does (a copy once kept stale views of its intruders' positions)."""
    import copy
    import pickle

    from freeflight import FreeFlightVecEnv

    env = FreeFlightEnv(n_routes=5)
    env.reset(seed=3)
    env.step(KEEP)
    clones = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    for _ in range(30):
        expected = env.step(KEEP)[0]
        for clone in clones:
            np.testing.assert_array_equal(clone.step(KEEP)[0], expected)
    venv = FreeFlightVecEnv(2, n_routes=5)
    venv.seed(3)
    venv.reset()
    vec_clones = [copy.deepcopy(venv), pickle.loads(pickle.dumps(venv))]
    for _ in range(30):
        expected = venv.step(np.full(2, KEEP))[0]
        for clone in vec_clones:
            np.testing.assert_array_equal(clone.step(np.full(2, KEEP))[0], expected)


@pytest.mark.parametrize("action", [9, -1, 1.5, "4", None, np.array([1, 2])])
def test_bad_actions(action):
    env = FreeFlightEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Discrete\\(9\\)"):
        env.step(action)


def test_numpy_actions_accepted():
    env = FreeFlightEnv()
    env.reset(seed=0)
    env.step(np.int64(4))
    env.step(np.array(4))
    env.step(np.array([4]))


@pytest.mark.parametrize(
    "options, match",
    [
        ({"n_routes": 30}, "n_routes"),
        ({"wind": 3}, "unknown reset option"),
        ({"goal": [900, 100]}, "inside the airspace"),
        ({"ownship_speed": 9.0}, "ownship_speed"),
        ({"routes": [[[0, 0], [0, 0]]]}, "start equals its end"),
        ({"routes": FAR_ROUTE, "intruder_positions": [[1, 1], [2, 2]]}, "one position per route"),
        ({"goal": [1, 2, 3]}, "shape"),
    ],
)
def test_bad_reset_options(options, match):
    with pytest.raises(ValueError, match=match):
        FreeFlightEnv().reset(seed=0, options=options)


def test_global_observation_refuses_other_route_counts():
    with pytest.raises(ValueError, match="built for 5 routes"):
        FreeFlightEnv(n_routes=5, observation="global").reset(seed=0, options={"n_routes": 6})


def test_paired_scenarios_are_identical_across_envs():
    pairs = freeflight.paired_scenarios(5, n_routes=10, base_seed=100)
    first, second = FreeFlightEnv(), FreeFlightEnv(k_neighbors=3)
    for seed, options in pairs:
        np.testing.assert_array_equal(first.reset(seed=seed, options=options)[0], second.reset(seed=seed, options=options)[0])


def test_rgb_array_render():
    env = FreeFlightEnv(render_mode="rgb_array")
    env.reset(seed=0)
    env.step(KEEP)
    frame = env.render()
    assert frame.shape == (600, 600, 3) and frame.dtype == np.uint8
    assert frame.std() > 0
    env.close()


def test_record_video(tmp_path):
    pytest.importorskip("moviepy")
    env = gym.wrappers.RecordVideo(
        gym.make("freeflight/FreeFlight-v0", render_mode="rgb_array"), str(tmp_path), episode_trigger=lambda e: True
    )
    env.reset(seed=0)
    for _ in range(5):
        env.step(KEEP)
    env.close()
    assert list(tmp_path.glob("*.mp4"))


# ----------------------------------------------------------------------------- properties
@settings(max_examples=examples(25), deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_routes=st.integers(1, 25),
    k=st.integers(1, 6),
    repeat=st.integers(1, 6),
    relative=st.booleans(),
    actions=st.lists(st.integers(0, 8), min_size=1, max_size=60),
)
def test_invariants(seed, n_routes, k, repeat, relative, actions):
    env = FreeFlightEnv(n_routes=n_routes, k_neighbors=k, action_repeat=repeat, relative_positions=relative)
    obs, _ = env.reset(seed=seed)
    assert env.observation_space.contains(obs)
    total_steps = 0
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        assert env.observation_space.contains(obs)
        assert reward == pytest.approx(info["goal_reward"] + info["safety_reward"], abs=1e-12)
        assert 0 <= info["conflict_steps"] <= info["env_steps"] <= repeat
        assert info["is_conflict"] == (info["conflict_steps"] > 0)
        assert info["safety_reward"] <= 0.0
        total_steps += info["env_steps"]
        assert info["episode_env_steps"] == total_steps <= env.max_steps
        assert not (info["is_success"] and info["is_collision"])
        if terminated:
            assert info["is_success"] or info["is_collision"]
            break
        if truncated:
            assert total_steps == env.max_steps
            break
        assert not (info["is_success"] or info["is_collision"])
        assert info["env_steps"] == repeat


@settings(max_examples=examples(20), deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_routes=st.integers(1, 25))
def test_scenario_is_a_function_of_the_seed(seed, n_routes):
    first, _ = FreeFlightEnv(n_routes=n_routes).reset(seed=seed)
    env = FreeFlightEnv(n_routes=n_routes)
    env.reset(seed=seed + 1)
    second, info = env.reset(seed=seed)
    np.testing.assert_array_equal(first, second)
    # No intruder starts in conflict with the ownship.
    assert info["intruder_distance"] >= sc.MIN_START_SEPARATION
