"""FreeFlightVecEnv plays FreeFlightEnv's episodes, seed for seed: a property over settings (the neighbour mask
included) and action sequences.

Both envs run one core (freeflight.core); this checks what each adds around it: seeding, auto-reset,
SB3's terminal observation and ``TimeLimit.truncated``, rewards as float32, info dicts. Everything is
compared exactly, but for one documented rounding difference: the single env measures the goal
distance with ``math.hypot`` and the VecEnv with ``np.hypot`` (freeflight.backend), so the goal
distance, and a goal reward that ``progress_reward`` shapes with it, may differ in the last bits.
"""

import math

import numpy as np
from freeflight import FreeFlightEnv, FreeFlightVecEnv
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.profiles import examples

N_ENVS = 3
ROUNDED = {"goal_distance": 1e-12}  # px; the last bits of math.hypot against np.hypot


@st.composite
def env_settings(draw):
    observation = draw(st.sampled_from(["knn", "knn", "global"]))
    if observation == "global":
        n_routes = draw(st.integers(1, 25))
    else:
        n_routes = draw(st.one_of(st.integers(1, 25), st.tuples(st.integers(1, 12), st.integers(12, 25))))
    return {
        "n_routes": n_routes,
        "observation": observation,
        "k_neighbors": draw(st.integers(1, 5)),
        "neighbour_mask": draw(st.booleans()),
        "noise": draw(st.sampled_from([0.0, 1.0])),
        "relative_positions": draw(st.booleans()),
        "action_repeat": draw(st.sampled_from([1, 2, 5])),
        "progress_reward": draw(st.sampled_from([0.0, 1.0])),
        "max_steps": draw(st.integers(5, 60)),
    }


def assert_same_info(vec_info: dict, info: dict, shaped: bool) -> None:
    assert list(vec_info)[: len(info)] == list(info)  # same keys, same order, then SB3's terminal keys
    for key, value in info.items():
        got = vec_info[key]
        assert type(got) is type(value), (key, got, value)
        tolerance = ROUNDED.get(key, 1e-12 if shaped and key == "goal_reward" else None)
        if tolerance is None:
            assert got == value, (key, got, value)
        else:
            assert math.isclose(got, value, rel_tol=0, abs_tol=tolerance), (key, got, value)


@settings(max_examples=examples(40), deadline=None)
@given(kwargs=env_settings(), seed=st.integers(0, 2**31 - 1), actions=st.lists(st.integers(0, 8), min_size=3, max_size=150))
def test_vec_env_plays_the_single_envs_episodes(kwargs, seed, actions):
    shaped = kwargs["progress_reward"] != 0
    venv = FreeFlightVecEnv(N_ENVS, **kwargs)
    venv.seed(seed)
    envs = [FreeFlightEnv(**kwargs) for _ in range(N_ENVS)]
    obs = venv.reset()
    for i, env in enumerate(envs):
        np.testing.assert_array_equal(obs[i], env.reset(seed=seed + i)[0])
    steps = np.resize(np.array(actions), (max(1, len(actions) // N_ENVS) * 4, N_ENVS))  # long enough to end episodes
    for row in steps:
        obs, rewards, dones, infos = venv.step(row)
        assert rewards.dtype == np.float32 and dones.dtype == bool
        for i, env in enumerate(envs):
            single_obs, reward, terminated, truncated, info = env.step(int(row[i]))
            assert dones[i] == (terminated or truncated)
            if shaped:
                assert math.isclose(rewards[i], reward, rel_tol=1e-6, abs_tol=1e-7)
            else:
                assert rewards[i] == np.float32(reward)
            assert_same_info(infos[i], info, shaped)
            if dones[i]:
                assert set(infos[i]) - set(info) == {"terminal_observation", "TimeLimit.truncated"}
                np.testing.assert_array_equal(infos[i]["terminal_observation"], single_obs)
                assert infos[i]["TimeLimit.truncated"] is (truncated and not terminated)
                single_obs, _ = env.reset()  # the auto-reset continues the sub-env's generator, unseeded
            else:
                assert set(infos[i]) == set(info)
            np.testing.assert_array_equal(obs[i], single_obs)
        assert venv.get_attr("ownship_state") == [env.ownship_state for env in envs]


@settings(max_examples=examples(80), deadline=None)
@given(
    rows=st.integers(1, 80),
    slots=st.integers(1, 80),
    k=st.integers(1, 20),
    seed=st.integers(0, 2**32 - 1),
    ties=st.sampled_from(["none", "exact", "last bits"]),
)
def test_nearest_slots_is_the_stable_sort_whatever_the_shape(rows, slots, k, seed, ties):
    """Many rows take a cheaper path than a stable argsort (k argmins, or one sort of packed keys); each must
    pick the same slots, exact ties, distances equal but for their last bits, and padding included."""
    from freeflight.dynamics import FAR
    from freeflight.observation import nearest_slots

    rng = np.random.default_rng(seed)
    if ties == "exact":
        distances = rng.integers(0, 4, (rows, slots)).astype(float)
    elif ties == "last bits":  # a few values, each nudged by 0 to 40 ulps: equal keys above the packed slot bits
        distances = rng.choice([5.0, 18.5, 321.0], (rows, slots))
        distances += rng.integers(0, 41, (rows, slots)) * np.spacing(distances)
    else:
        distances = rng.random((rows, slots)) * 800
    counts = rng.integers(1, slots + 1, rows)
    distances[np.arange(slots)[None, :] >= counts[:, None]] = FAR  # unused slots
    order = np.argsort(distances, axis=1, kind="stable")
    expected = order[np.arange(rows)[:, None], np.minimum(np.arange(k)[None, :], counts[:, None] - 1)]
    np.testing.assert_array_equal(nearest_slots(distances, counts, k), expected)


@settings(max_examples=examples(60), deadline=None)
@given(slots=st.integers(1, 30), k=st.integers(1, 6), seed=st.integers(0, 2**32 - 1), ties=st.booleans())
def test_nearest_of_one_is_nearest_slots_for_one_row(slots, k, seed, ties):
    """The single env picks its neighbours in Python floats; it must pick the slots the arrays pick."""
    from freeflight.dynamics import FAR
    from freeflight.observation import nearest_of_one, nearest_slots

    rng = np.random.default_rng(seed)
    distances = rng.integers(0, 4, slots).astype(float) if ties else rng.random(slots) * 800
    count = int(rng.integers(1, slots + 1))
    distances[count:] = FAR
    expected = nearest_slots(distances[None, :], np.array([count]), k)[0]
    assert nearest_of_one(distances.tolist(), count, k) == expected.tolist()
