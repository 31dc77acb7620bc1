"""FreeFlightMultiAgentVecEnv: the same trajectories as the PettingZoo env, seed for seed; continuous
traffic as valid single-agent streams; the scenario queue and per-flight evaluation."""

import warnings

import freeflight
import numpy as np
import pytest
from freeflight import scenario as sc
from freeflight.info import INFO_KEYS
from freeflight.pilots import HeuristicPilot
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.vec_env import VecMonitor

from sb3_safedqn.evaluation import evaluate_safety
from tests.profiles import examples

TERMINAL_KEYS = ("terminal_observation", "TimeLimit.truncated")


def _same_info(vec_info, pz_info):
    assert {k: v for k, v in vec_info.items() if k not in TERMINAL_KEYS} == pz_info


def seek(obs, relative):
    """Turn towards the goal at full speed (so that flights succeed, and meet head on), from observations."""
    own = obs[:, -8:].astype(np.float64)
    goal = own[:, 6:8] * 800 + (own[:, :2] * 800 if relative else 0)
    bearing = np.arctan2(goal[:, 1] - own[:, 1] * 800, goal[:, 0] - own[:, 0] * 800) - own[:, 5] * 2 * np.pi
    bearing = (bearing + np.pi) % (2 * np.pi) - np.pi
    return 6 + np.where(np.abs(bearing) < sc.HEADING_STEP, 1, np.where(bearing > 0, 0, 2))


def play_both(n_airspaces, n_aircraft, env_kwargs, seed, decisions, action_seed):
    """Play a VecEnv of scenarios played out against one ParallelEnv per airspace, with the same random
    actions; compare every live aircraft's observation, reward, ending and info at every step, and
    return what happened."""
    venv = freeflight.FreeFlightMultiAgentVecEnv(n_airspaces, n_aircraft, respawn=False, **env_kwargs)
    envs = [freeflight.parallel_env(n_aircraft=n_aircraft, **env_kwargs) for _ in range(n_airspaces)]
    venv.seed(seed)
    obs = venv.reset()
    current = []
    for s, env in enumerate(envs):
        pz_obs, pz_infos = env.reset(seed=seed + s)
        current.append(pz_obs)
    agents = envs[0].possible_agents
    for s in range(n_airspaces):
        for i, agent in enumerate(agents):
            assert np.array_equal(obs[s * n_aircraft + i], current[s][agent])
    rng = np.random.default_rng(action_seed)
    counts = {"collisions": 0, "successes": 0, "truncations": 0, "resets": 0}
    relative = venv.settings.relative_positions
    for _ in range(decisions):
        actions = np.where(rng.random(venv.num_envs) < 0.3, rng.integers(9, size=venv.num_envs), seek(obs, relative))
        obs, rewards, dones, infos = venv.step(actions)
        for s, env in enumerate(envs):
            flying = list(env.agents)
            step = env.step({agent: int(actions[s * n_aircraft + agents.index(agent)]) for agent in flying})
            pz_obs, pz_rewards, terminated, truncated, pz_infos = step
            assert set(pz_obs) == set(flying)
            for i, agent in enumerate(agents):
                row = s * n_aircraft + i
                if agent not in flying:  # waiting for the airspace's next scenario
                    assert not dones[row] and rewards[row] == 0 and infos[row]["env_steps"] == 0
                    continue
                assert rewards[row] == np.float32(pz_rewards[agent])
                _same_info(infos[row], pz_infos[agent])
                ended = terminated[agent] or truncated[agent]
                assert dones[row] == ended
                if ended:
                    assert np.array_equal(infos[row]["terminal_observation"], pz_obs[agent])
                    assert infos[row]["TimeLimit.truncated"] == truncated[agent]
                    counts["collisions"] += pz_infos[agent]["is_collision"]
                    counts["successes"] += pz_infos[agent]["is_success"]
                    counts["truncations"] += truncated[agent]
                else:
                    assert np.array_equal(obs[row], pz_obs[agent])
            if not env.agents:  # the scenario is over: both start the airspace's next one from its generator
                counts["resets"] += 1
                pz_obs, _ = env.reset()
                for i, agent in enumerate(agents):
                    assert np.array_equal(obs[s * n_aircraft + i], pz_obs[agent])
    return counts


env_settings = st.fixed_dictionaries(
    {
        "n_routes": st.one_of(st.integers(0, 4), st.tuples(st.integers(0, 2), st.integers(2, 5))),
        "k_neighbors": st.integers(1, 4),
        "neighbour_mask": st.booleans(),
        "action_repeat": st.sampled_from([1, 2, 5]),
        "noise": st.sampled_from([0.0, 1.0]),
        "relative_positions": st.booleans(),
        "progress_reward": st.sampled_from([0.0, 1.0]),
        "max_steps": st.integers(10, 120),
    }
)


@settings(max_examples=examples(25), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n_airspaces=st.integers(1, 3),
    n_aircraft=st.integers(1, 6),
    env_kwargs=env_settings,
    seed=st.integers(0, 10_000),
    action_seed=st.integers(0, 10_000),
)
# Two aircraft collide at the third of five env steps while other airspaces fly on: the rows' info and
# terminal observation are those of their last env step (the VecEnv once reported the 1e9 px sentinel).
@example(
    n_airspaces=3, n_aircraft=2, seed=166, action_seed=1,
    env_kwargs={"n_routes": (0, 2), "k_neighbors": 1, "action_repeat": 5, "noise": 1.0,
                "relative_positions": False, "progress_reward": 0.0, "max_steps": 111},
)  # fmt: skip
def test_vec_env_plays_the_parallel_envs_trajectories(n_airspaces, n_aircraft, env_kwargs, seed, action_seed):
    play_both(n_airspaces, n_aircraft, env_kwargs, seed, 40, action_seed)


def test_the_equality_runs_cover_every_ending():
    """The property above is only as good as what it plays: collisions, successes, truncations and new scenarios."""
    totals = {"collisions": 0, "successes": 0, "truncations": 0, "resets": 0}
    cases = [
        (2, 6, {"action_repeat": 1, "max_steps": 60, "n_routes": 2}, 0),
        (3, 12, {"action_repeat": 5, "max_steps": 1000, "n_routes": 0, "noise": 0.0}, 1),
        (3, 3, {"action_repeat": 2, "max_steps": 30, "n_routes": (0, 3), "relative_positions": True}, 2),
    ]
    for n_airspaces, n_aircraft, kwargs, seed in cases:
        for key, value in play_both(n_airspaces, n_aircraft, kwargs, seed, 150, seed).items():
            totals[key] += value
    assert min(totals.values()) >= 5 and totals["resets"] >= 10, totals


def test_queued_flights_replay_the_parallel_env_seed_for_seed():
    n = 4
    venv = freeflight.FreeFlightMultiAgentVecEnv(2, n, n_routes=1)
    venv.queue_scenarios(freeflight.multi_agent_flights(3, n, base_seed=50), tags=range(3 * n))
    obs = venv.reset()
    assert venv.episode_seeds[:n] == [200, 201, 202, 203] and venv.episode_tags == list(range(2 * n))
    for airspace, seed in ((0, 50), (1, 51)):
        pz_obs, _ = freeflight.parallel_env(n_aircraft=n, n_routes=1).reset(seed=seed)
        assert all(np.array_equal(obs[airspace * n + i], pz_obs[f"aircraft_{i}"]) for i in range(n))
    assert venv.queued == n and venv.airspace_seeds == [50, 51]


def test_continuous_traffic_keeps_every_row_a_valid_stream():
    venv = freeflight.FreeFlightMultiAgentVecEnv(4, 10, max_steps=240, action_repeat=2)
    venv.seed(0)
    obs = venv.reset()
    rng = np.random.default_rng(0)
    ends = {"collision": 0, "success": 0, "truncated": 0}
    steps = np.zeros(venv.num_envs, dtype=int)
    for _ in range(400):
        actions = np.where(rng.random(venv.num_envs) < 0.2, rng.integers(9, size=venv.num_envs), seek(obs, False))
        obs, rewards, dones, infos = venv.step(actions)
        assert venv.alive.all()  # nobody waits: a finished aircraft respawns at once
        assert all(info["env_steps"] > 0 for info in infos)  # every row's transition is a flown decision
        steps += [info["env_steps"] for info in infos]
        for row in np.flatnonzero(dones).tolist():
            info = infos[row]
            assert venv.observation_space.contains(info["terminal_observation"])
            assert info["TimeLimit.truncated"] == (not (info["is_collision"] or info["is_success"]))
            if info["TimeLimit.truncated"]:
                assert steps[row] == 240
            ends["collision"] += info["is_collision"]
            ends["success"] += info["is_success"]
            ends["truncated"] += info["TimeLimit.truncated"]
            steps[row] = 0
            # The new flight: at its start, on the boundary, clear of everyone else in its airspace.
            state = venv.get_attr("ownship_state", row)[0]
            assert venv.get_attr("ownship_steps", row)[0] == 0
            others = np.delete(venv.get_attr("aircraft_positions", row)[0], row % 10, axis=0)
            assert np.hypot(*(others - [state["x"], state["y"]]).T).min() >= sc.MIN_START_SEPARATION
        assert (steps <= 240).all()
    assert min(ends.values()) >= 3, ends


def test_sb3_trains_one_shared_model_on_every_aircraft():
    venv = VecMonitor(freeflight.FreeFlightMultiAgentVecEnv(2, 5, max_steps=50))
    model = DQN("MlpPolicy", venv, learning_starts=100, buffer_size=2_000, train_freq=1, seed=0)
    model.learn(1_500)
    assert model.replay_buffer.size() == 1_500 // 10 and model.num_timesteps == 1_500
    assert len(model.ep_info_buffer) > 0  # flights ended and were counted per row


def test_ppo_trains_on_every_aircraft_with_the_same_rows():
    venv = VecMonitor(freeflight.FreeFlightMultiAgentVecEnv(2, 4, max_steps=40))
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=64, n_epochs=1, seed=0)
    model.learn(2 * 16 * 8)
    assert model.num_timesteps == 256 and (model.rollout_buffer.buffer_size, model.rollout_buffer.n_envs) == (16, 8)
    assert len(model.ep_info_buffer) > 0


def test_evaluate_safety_counts_flights_as_the_parallel_env_plays_them():
    n, k = 5, 3
    pilot = HeuristicPilot(k_neighbors=k)
    plan = freeflight.multi_agent_flights(4, n, base_seed=20)
    venv = freeflight.FreeFlightMultiAgentVecEnv(3, n)
    metrics = evaluate_safety(pilot, venv, scenarios=plan)
    records = metrics.records
    assert records.seeds == [seed for seed, _ in plan] and metrics.episodes == 20
    expected = {"collision": [], "success": [], "env_steps": [], "score": []}
    for airspace in range(20, 24):
        env = freeflight.parallel_env(n_aircraft=n)
        obs, _ = env.reset(seed=airspace)
        outcome: dict = {}
        score = dict.fromkeys(env.possible_agents, 0.0)
        steps = dict.fromkeys(env.possible_agents, 0)
        while env.agents:
            actions = {agent: int(pilot.predict(obs[agent])[0]) for agent in env.agents}
            obs, rewards, terminated, truncated, infos = env.step(actions)
            for agent in rewards:
                score[agent] += rewards[agent]
                steps[agent] += infos[agent]["env_steps"]
                if terminated[agent] or truncated[agent]:
                    outcome[agent] = infos[agent]
        for agent in env.possible_agents:
            expected["collision"].append(outcome[agent]["is_collision"])
            expected["success"].append(outcome[agent]["is_success"])
            expected["env_steps"].append(steps[agent])
            expected["score"].append(score[agent])
    assert records.collision == expected["collision"] and records.success == expected["success"]
    assert records.env_steps == expected["env_steps"]
    assert np.allclose(records.score, expected["score"], rtol=1e-6)
    # Each scenario's summary: its duration is its longest flight, its largest conflict cluster at least 1.
    summaries = {s.airspace_seed: s for s in venv.completed_scenarios if s.airspace_seed is not None}
    for airspace in range(20, 24):
        durations = expected["env_steps"][(airspace - 20) * n : (airspace - 19) * n]
        assert summaries[airspace].env_steps == max(durations) and summaries[airspace].largest_cluster >= 1


def test_a_continuous_airspace_drains_into_the_queue():
    """A pending seed starts continuous traffic; queued flights still get played once its aircraft have landed."""
    n = 3
    venv = freeflight.FreeFlightMultiAgentVecEnv(2, n, max_steps=60)
    venv.seed(5)  # as an SB3 model does when it is built on the env
    plan = freeflight.multi_agent_flights(3, n, base_seed=40)
    metrics = evaluate_safety(HeuristicPilot(), venv, scenarios=plan, n_bootstrap=0)
    assert metrics.records.seeds == [seed for seed, _ in plan]
    # The drained continuous scenarios are not summarised; the queued ones are, once each.
    assert sorted(s.airspace_seed for s in venv.completed_scenarios) == [40, 41, 42]


def test_flights_left_out_of_the_queue_fly_untagged():
    n = 4
    venv = freeflight.FreeFlightMultiAgentVecEnv(1, n)
    venv.queue_scenarios([(7 * n + 1, None), (7 * n + 3, None)], tags=["b", "d"])
    venv.reset()
    assert venv.airspace_seeds == [7] and venv.episode_tags == [None, "b", None, "d"]
    metrics = evaluate_safety(HeuristicPilot(), venv, scenarios=[(7 * n + 1, None), (7 * n + 3, None)])
    assert metrics.records.seeds == [29, 31]


def test_seeding_options_get_attr_and_bad_input():
    venv = freeflight.FreeFlightMultiAgentVecEnv(3, 2, n_routes=2)
    assert venv.num_envs == 6 and venv.seed(10) == [10, 10, 11, 11, 12, 12]
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros(6, dtype=int))
    with pytest.raises(AttributeError, match="reset"):
        venv.get_attr("ownship_state")
    venv.set_options({"n_routes": 4})
    venv.reset()
    assert venv.airspace_seeds == [10, 11, 12]
    assert [len(p) for p in venv.get_attr("intruder_positions")] == [4] * 6
    assert venv.get_attr("n_aircraft") == [2] * 6 and venv.get_attr("k_neighbors", [0]) == [3]
    with pytest.raises(AttributeError, match="has no 'trail'"):
        venv.get_attr("trail")
    with pytest.raises(IndexError):
        venv.get_attr("goal", 6)
    with pytest.raises(ValueError, match="6 ints"):
        venv.step(np.zeros(5, dtype=int))
    with pytest.raises(ValueError, match="Discrete"):
        venv.step(np.full(6, 9))
    with pytest.raises(ValueError, match="n_scenarios"):
        freeflight.FreeFlightMultiAgentVecEnv(0, 2)
    with pytest.raises(ValueError, match="a flight's seed must be an int >= 0"):
        venv.queue_scenarios([(0, None), (-1, None)])
    with pytest.raises(TypeError, match="pair"):
        venv.queue_scenarios([3])
    with pytest.raises(TypeError, match="options"):
        venv.queue_scenarios([(3, "n_routes=2")])
    assert venv.queued == 0  # all or nothing
    with pytest.raises(ValueError, match="render"):
        freeflight.FreeFlightMultiAgentVecEnv(1, 2, render_mode="rgb_array")
    with pytest.raises(AttributeError, match="fixed"):
        venv.set_attr("noise", 0.0)
    infos = venv.step(np.full(6, 4))[3]
    assert all(list(info)[: len(INFO_KEYS)] == list(INFO_KEYS) for info in infos)


def test_respawn_false_warns_that_it_is_no_training_stream_and_alive_masks_the_waiting_rows():
    """respawn=False plays scenarios out: a landed aircraft's row waits (reward 0, no done) and then jumps to
    the next scenario without a done. SB3's learners cannot skip rows, so the VecEnv says so where it is
    built; ``alive``, read before a step, marks exactly the rows whose transitions that step are flown."""
    from freeflight.multi_agent_vec_env import WaitingRowsWarning

    with pytest.warns(WaitingRowsWarning, match="not a training stream"):
        venv = freeflight.FreeFlightMultiAgentVecEnv(2, 4, respawn=False, max_steps=400, action_repeat=5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", WaitingRowsWarning)
        freeflight.FreeFlightMultiAgentVecEnv(2, 4)  # continuous traffic: every row a valid stream, no warning
    venv.seed(3)
    obs = venv.reset()
    rng = np.random.default_rng(0)
    waited = restarted = 0
    for _ in range(120):
        flying = venv.alive
        actions = np.where(rng.random(venv.num_envs) < 0.3, rng.integers(9, size=venv.num_envs), seek(obs, False))
        obs, rewards, dones, infos = venv.step(actions)
        steps = np.array([info["env_steps"] for info in infos])
        assert (steps[flying] > 0).all()  # every row in the air flew the decision
        assert (steps[~flying] == 0).all() and (rewards[~flying] == 0).all() and not dones[~flying].any()
        waited += int((~flying).sum())
        restarted += int((~flying & venv.alive).sum())  # waited, and now flies the next scenario: no done between
    assert waited > 50 and restarted > 0
