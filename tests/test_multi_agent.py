"""Multi-agent FreeFlight as a PettingZoo ParallelEnv: the API, seeding, episode ends, observations,
rewards, rendering and the checks on bad input."""

import math
import warnings

import freeflight
import numpy as np
import pytest
from freeflight import boundary
from freeflight import scenario as sc
from freeflight.info import INFO_KEYS
from freeflight.multi_agent_scenario import BoundaryFull as MultiAgentBoundaryFull
from freeflight.multi_agent_scenario import MultiAgentSettings, draw_airspace_scenario, draw_flight
from freeflight.observation import observation_bounds
from hypothesis import given, settings
from hypothesis import strategies as st
from pettingzoo.test import parallel_api_test, parallel_seed_test

from tests.profiles import examples


def keep(env):
    return dict.fromkeys(env.agents, 4)


def test_parallel_api_test_passes():
    env = freeflight.parallel_env(n_aircraft=5, n_routes=3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=1000)
    # The only warning: the option PettingZoo's test passes, which no env knows.
    assert [str(w.message) for w in caught if "unknown reset option" not in str(w.message)] == []


def test_parallel_seed_test_passes():
    parallel_seed_test(lambda: freeflight.parallel_env(n_aircraft=4, n_routes=(0, 3)))


def test_reset_with_a_seed_is_reproducible_and_seeds_differ():
    env = freeflight.parallel_env(n_aircraft=6, n_routes=2)
    first, _ = env.reset(seed=7)
    rewards = [env.step(keep(env))[1] for _ in range(5)]
    again, _ = env.reset(seed=7)
    assert all(np.array_equal(first[a], again[a]) for a in env.possible_agents)
    assert [env.step(keep(env))[1] for _ in range(5)] == rewards
    other, _ = env.reset(seed=8)
    assert not np.array_equal(first["aircraft_0"], other["aircraft_0"])


def test_spaces_are_the_single_envs():
    env = freeflight.parallel_env(n_aircraft=3, k_neighbors=4, relative_positions=True)
    low, high = observation_bounds(4, True)
    single = freeflight.FreeFlightEnv(k_neighbors=4, relative_positions=True)
    assert env.possible_agents == ["aircraft_0", "aircraft_1", "aircraft_2"]
    for agent in env.possible_agents:
        space = env.observation_space(agent)
        assert space.shape == single.observation_space.shape == (4 * 4 + 8,)
        assert np.array_equal(space.low, low) and np.array_equal(space.high, high)
        assert env.action_space(agent).n == single.action_space.n == 9
    obs, infos = env.reset(seed=0)
    assert all(env.observation_space(a).contains(o) for a, o in obs.items())
    assert all(list(info) == list(INFO_KEYS) for info in infos.values())


def test_starts_and_goals_are_drawn_as_routes_are():
    settings = MultiAgentSettings(n_aircraft=20)
    for seed in range(20):
        scenario = draw_airspace_scenario(settings, np.random.default_rng(seed))
        on_side = lambda p: np.isclose(p, sc.SPAWN_MARGIN) | np.isclose(p, sc.AIRSPACE_SIZE - sc.SPAWN_MARGIN)  # noqa: E731
        assert on_side(scenario.start).any(axis=1).all() and on_side(scenario.goal).any(axis=1).all()
        assert (np.hypot(*(scenario.goal - scenario.start).T) >= sc.MIN_ROUTE_LENGTH).all()
        gaps = np.hypot(*(scenario.start[:, None] - scenario.start[None]).transpose(2, 0, 1))
        assert gaps[~np.eye(20, dtype=bool)].min() >= sc.MIN_START_SEPARATION
        towards = np.mod(np.arctan2(*(scenario.goal - scenario.start).T[::-1]), 2 * math.pi)
        assert np.allclose(scenario.heading, towards)


def _starts_keep_their_separation(scenario):
    on_side = np.isclose(scenario.start, sc.SPAWN_MARGIN) | np.isclose(scenario.start, sc.AIRSPACE_SIZE - sc.SPAWN_MARGIN)
    assert on_side.any(axis=1).all()
    assert (np.hypot(*(scenario.goal - scenario.start).T) >= sc.MIN_ROUTE_LENGTH).all()
    gaps = np.hypot(*(scenario.start[:, None] - scenario.start[None]).transpose(2, 0, 1))
    return gaps[~np.eye(len(gaps), dtype=bool)].min() >= sc.MIN_START_SEPARATION


@pytest.mark.parametrize("n_aircraft", [40, 55, boundary.MAX_AIRCRAFT])
def test_every_count_the_boundary_holds_starts_37_px_apart(n_aircraft):
    """Up to 72 aircraft every start keeps 37 px from the others and from the route intruders (random
    starts jam above about 50: the draw then falls back to the clear part of the boundary, and to the
    72-point lattice)."""
    settings = MultiAgentSettings(n_aircraft=n_aircraft, n_routes=25)
    for seed in range(8):
        scenario = draw_airspace_scenario(settings, np.random.default_rng(seed))
        assert _starts_keep_their_separation(scenario)
        # ... and so do the route intruders (100 random draws once left them near the starts of crowded airspaces)
        gaps = np.hypot(*(scenario.intruder_position[:, None] - scenario.start[None]).transpose(2, 0, 1))
        assert gaps.min() >= sc.MIN_START_SEPARATION


def test_the_boundary_capacity_is_its_geometry():
    assert boundary.MAX_AIRCRAFT == 4 * int((sc.AIRSPACE_SIZE - 2 * sc.SPAWN_MARGIN) // sc.MIN_START_SEPARATION) == 72
    gaps = np.hypot(*(boundary.START_LATTICE[:, None] - boundary.START_LATTICE[None]).transpose(2, 0, 1))
    assert len(boundary.START_LATTICE) == 72 and gaps[~np.eye(72, dtype=bool)].min() >= sc.MIN_START_SEPARATION
    with pytest.raises(ValueError, match="n_aircraft must be at most 72"):
        MultiAgentSettings(n_aircraft=73)
    with pytest.raises(ValueError, match="n_aircraft must be at most 72"):
        freeflight.FreeFlightMultiAgentVecEnv(1, 100)  # once accepted: 33 of 100 aircraft gone after the first decision


def test_a_full_boundary_respawns_at_its_farthest_point_or_refuses():
    full, rng = boundary.START_LATTICE, np.random.default_rng(0)
    assert boundary.free_point(rng, full) is None  # 72 starts 38.9 px apart leave no gap of 37 px
    side, farthest = boundary.farthest_point(full)
    flight = draw_flight(rng, full, 10, 1.0)  # a respawn into a full boundary: as far from everyone as it can
    assert np.array_equal(flight.start, farthest)
    assert np.hypot(*(full - farthest).T).min() == pytest.approx(700 / 18 / 2)  # midway between two lattice points
    with pytest.raises(MultiAgentBoundaryFull):
        draw_flight(rng, full, 10, 1.0, when_full="raise")


@settings(max_examples=examples(40), deadline=None)
@given(
    points=st.lists(st.tuples(st.floats(0, 800), st.floats(0, 800)), min_size=1, max_size=60),
    seed=st.integers(0, 2**32 - 1),
)
def test_free_points_of_the_boundary_clear_everyone(points, seed):
    avoid = np.array(points)
    rng = np.random.default_rng(seed)
    found = boundary.free_point(rng, avoid)
    grid = np.concatenate([np.stack([boundary.point(side, t) for t in np.linspace(50, 750, 701)]) for side in range(4)])
    clear = np.hypot(*(grid[:, None] - avoid[None]).transpose(2, 0, 1)).min(axis=1) >= sc.MIN_START_SEPARATION + 1e-3
    if found is None:
        assert not clear.any()  # nothing was missed
        side, start = boundary.farthest_point(avoid)
    else:
        side, start = found
        assert np.hypot(*(avoid - start).T).min() >= sc.MIN_START_SEPARATION
    assert np.isclose(start[[1, 0, 1, 0][side]], [50, 750, 750, 50][side])  # on the side it names
    flight = draw_flight(rng, avoid, 10, 1.0)
    assert np.hypot(*(avoid - flight.start).T).min() >= sc.MIN_START_SEPARATION or not clear.any()
    assert np.hypot(*(flight.goal - flight.start)) >= sc.MIN_ROUTE_LENGTH


HEAD_ON = {"starts": [[300, 400], [330, 400], [100, 100]], "goals": [[700, 400], [10, 400], [100, 700]]}


def test_both_aircraft_of_an_nmac_terminate_and_leave_the_airspace():
    env = freeflight.parallel_env(n_aircraft=3, noise=0.0, action_repeat=1, relative_positions=True)
    env.reset(seed=0, options=HEAD_ON)
    steps = 0
    while len(env.agents) == 3:
        obs, rewards, terminated, truncated, infos = env.step(keep(env))
        steps += 1
    assert steps == math.ceil((30 - sc.NMAC_DISTANCE) / (2 * env.scenario.speed[:2].mean()))
    for agent in ("aircraft_0", "aircraft_1"):
        assert terminated[agent] and not truncated[agent]
        assert infos[agent]["is_collision"] and not infos[agent]["is_success"]
        assert rewards[agent] == infos[agent]["goal_reward"] + infos[agent]["safety_reward"] == -1.0
    assert not terminated["aircraft_2"] and not infos["aircraft_2"]["is_collision"]
    assert env.agents == ["aircraft_2"]
    # The last aircraft is alone: every slot shows the phantom at the farthest corner, standing still.
    obs, *_ = env.step(keep(env))
    own = np.array([env.aircraft_states[2]["x"], env.aircraft_states[2]["y"]])
    corner = np.array([800.0, 800.0])  # the aircraft flies from (100, 100) towards (100, 700)
    others = obs["aircraft_2"][:12].reshape(3, 4)
    assert np.allclose(others[:, :2] * 800, corner - own, atol=1e-3) and np.allclose(others[:, 2:], 0.5)
    assert env.largest_cluster == 2


def test_conflicts_count_for_both_aircraft_and_clusters_join():
    env = freeflight.parallel_env(n_aircraft=4, noise=0.0, action_repeat=5)
    options = {"starts": [[300, 400], [315, 400], [330, 400], [600, 100]],
               "goals": [[300, 700], [315, 700], [330, 700], [600, 700]], "speeds": [2.0] * 4}  # fmt: skip
    env.reset(seed=0, options=options)
    _, rewards, _, _, infos = env.step(keep(env))
    for agent in ("aircraft_0", "aircraft_1", "aircraft_2"):
        assert infos[agent]["is_conflict"] and infos[agent]["conflict_steps"] == 5
        assert infos[agent]["safety_reward"] == -0.5 * 5
    assert infos["aircraft_3"]["conflict_steps"] == 0 and rewards["aircraft_3"] == pytest.approx(-0.0005)
    assert env.largest_cluster == 3  # 0-1 and 1-2 in conflict: one cluster of three, though 0 and 2 are 30 px apart


def test_an_aircraft_terminates_at_its_goal_and_the_others_fly_on():
    env = freeflight.parallel_env(n_aircraft=2, noise=0.0, action_repeat=5)
    env.reset(seed=0, options={"starts": [[400, 400], [100, 100]], "goals": [[420, 400], [100, 700]]})
    _, rewards, terminated, _, infos = env.step(keep(env))
    assert terminated == {"aircraft_0": True, "aircraft_1": False}
    assert infos["aircraft_0"]["is_success"] and rewards["aircraft_0"] > 0.99
    assert infos["aircraft_0"]["env_steps"] < 5 and infos["aircraft_1"]["env_steps"] == 5
    assert env.agents == ["aircraft_1"]
    with pytest.raises(ValueError, match="missing"):
        env.step({})
    with pytest.raises(ValueError, match="not flying"):
        env.step({"aircraft_0": 4, "aircraft_1": 4})


def test_every_agent_still_flying_truncates_at_the_step_limit():
    env = freeflight.parallel_env(n_aircraft=5, max_steps=20, action_repeat=5)
    env.reset(seed=3)
    for _ in range(4):
        _, _, terminated, truncated, _ = env.step(keep(env))
    assert all(truncated.values()) and not any(terminated.values())
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_observation_lists_the_nearest_others_controlled_or_not():
    """Three aircraft and two route intruders, hand placed: the k = 4 nearest, sorted, with relative positions."""
    env = freeflight.parallel_env(n_aircraft=3, n_routes=2, noise=0.0, action_repeat=1, k_neighbors=4, relative_positions=True)
    obs, _ = env.reset(seed=1, options={"starts": [[400, 400], [460, 400], [400, 300]], "goals": [[400, 700]] * 3})
    own = np.array([400.0, 400.0])
    others = obs["aircraft_0"][:16].reshape(4, 4)
    aircraft = [np.array([460.0, 400.0]), np.array([400.0, 300.0])]
    intruders = env.intruder_positions
    candidates = sorted([(np.hypot(*(p - own)), p) for p in aircraft + list(intruders)], key=lambda c: c[0])
    expected = np.array([p - own for _, p in candidates[:4]]) / 800
    assert np.allclose(others[:, :2], expected, atol=1e-6)
    # Aircraft 1's speed and heading show as its velocity features, as an intruder's would.
    state = env.aircraft_states[1]
    velocity = np.array([math.cos(state["heading"]), math.sin(state["heading"])]) * state["speed"]
    row = [i for i, (_, p) in enumerate(candidates[:4]) if np.array_equal(p, aircraft[0])][0]
    assert np.allclose(others[row, 2:], (velocity + sc.MAX_SPEED) / (2 * sc.MAX_SPEED), atol=1e-6)


def test_fewer_others_than_k_repeat_the_farthest():
    env = freeflight.parallel_env(n_aircraft=2, k_neighbors=3)
    obs, _ = env.reset(seed=0)
    slots = obs["aircraft_0"][:12].reshape(3, 4)
    assert np.array_equal(slots[0], slots[1]) and np.array_equal(slots[1], slots[2])
    assert np.allclose(slots[0, :2] * 800, env.aircraft_positions[1], atol=1e-3)


def test_rendering_draws_frames_and_trails():
    env = freeflight.parallel_env(n_aircraft=4, n_routes=2, render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(10):
        env.step(keep(env))
    frame = env.render()
    assert frame.shape == (600, 600, 3) and frame.dtype == np.uint8 and frame.std() > 0
    assert all(len(trail) == 51 for trail in env.trails)
    env.close()
    with pytest.raises(ValueError, match="render_mode"):
        freeflight.parallel_env(render_mode="video")


def test_bad_settings_and_options_are_refused():
    with pytest.raises(ValueError, match="n_aircraft"):
        freeflight.parallel_env(n_aircraft=0)
    with pytest.raises(ValueError, match="'knn'"):
        freeflight.parallel_env(observation="global", n_routes=3)
    with pytest.raises(TypeError, match="unknown FreeFlight setting"):
        freeflight.parallel_env(n_agents=3)
    with pytest.raises(ValueError, match="n_routes"):
        freeflight.FreeFlightEnv(n_routes=0)  # the single env needs an intruder; the multi-agent env does not
    env = freeflight.parallel_env(n_aircraft=2)
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        env.reset(seed=0, options={"starts": [[1, 2]]})
    with pytest.raises(ValueError, match="inside the airspace"):
        env.reset(seed=0, options={"goals": [[1, 2], [900, 2]]})
    with pytest.raises(ValueError, match="speeds"):
        env.reset(seed=0, options={"speeds": [0.1, 2.0]})
    with pytest.warns(UserWarning, match="unknown reset option"):
        env.reset(seed=0, options={"colour": "red"})
    with pytest.raises(ValueError, match="action"):
        env.step({"aircraft_0": 9, "aircraft_1": 0})
    with pytest.raises(KeyError, match="unknown agent"):
        env.action_space("aircraft_7")
    venv = freeflight.FreeFlightMultiAgentVecEnv(1, 2)
    venv.queue_scenarios([(0, {"colour": "red"})])
    with pytest.raises(ValueError, match="unknown reset option"):  # the VecEnv has no API test to please
        venv.reset()
