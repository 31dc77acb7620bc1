"""Golden trajectories of FreeFlightMultiAgentVecEnv and the PettingZoo env: digests of long seeded runs.

The fixture ``tests/data/multi_agent_golden.json`` was written from the code at commit 8e6ec72, before
the multi-agent core was made faster at 50 aircraft (measurements restricted to the airspaces that
changed, conflict clusters computed only where they can grow, the k nearest picked by one sort of
packed keys); ``tests/test_multi_agent_golden.py`` replays every case and compares. The runs cover
continuous traffic (respawns) and scenarios played out (waits, new scenarios, the queue, the
conflict-cluster summaries) from 1 to 50 aircraft, with and without route traffic, k from 1 to 16.

    python -m tests.multi_agent_golden            # print the digests of the current code
    python -m tests.multi_agent_golden --write    # rewrite the fixture (only on purpose!)
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
from typing import Any

import numpy as np

from tests.freeflight_golden import _Streams

FIXTURE = pathlib.Path(__file__).parent / "data" / "multi_agent_golden.json"

#: (name, env kwargs, run settings): ``airspaces`` x ``aircraft`` rows, ``steps`` VecEnv steps, ``respawn``.
CASES: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
    ("a10_k3", {}, {"airspaces": 4, "aircraft": 10, "steps": 150, "seed": 0}),
    ("a10_k3_repeat1", {"action_repeat": 1}, {"airspaces": 3, "aircraft": 10, "steps": 300, "seed": 1}),
    ("a50_k3_repeat1", {"action_repeat": 1, "max_steps": 400}, {"airspaces": 3, "aircraft": 50, "steps": 300, "seed": 2}),
    (
        "a50_k16_relative",
        {"k_neighbors": 16, "relative_positions": True, "action_repeat": 2},
        {"airspaces": 2, "aircraft": 50, "steps": 200, "seed": 3},
    ),
    (
        "a50_k16_routes",
        {"k_neighbors": 16, "n_routes": 10, "action_repeat": 1, "progress_reward": 1.0},
        {"airspaces": 2, "aircraft": 50, "steps": 200, "seed": 4},
    ),
    (
        "a30_k5_routes_range",
        {"k_neighbors": 5, "n_routes": (0, 25), "action_repeat": 3, "max_steps": 120},
        {"airspaces": 3, "aircraft": 30, "steps": 150, "seed": 5},
    ),
    (
        "a20_k20_few",
        {"k_neighbors": 20, "n_routes": 2, "action_repeat": 1, "max_steps": 80},
        {"airspaces": 3, "aircraft": 20, "steps": 150, "seed": 6},
    ),
    (
        "a1_k2",
        {"k_neighbors": 2, "n_routes": (0, 2), "action_repeat": 2, "max_steps": 60},
        {"airspaces": 4, "aircraft": 1, "steps": 120, "seed": 7},
    ),
    (
        "a8_played_out",
        {"action_repeat": 5, "noise": 0.0, "max_steps": 200},
        {"airspaces": 3, "aircraft": 8, "steps": 200, "seed": 8, "respawn": False},
    ),
    (
        "a50_played_out_queue",
        {"k_neighbors": 16, "action_repeat": 2, "max_steps": 300, "n_routes": 3},
        {"airspaces": 2, "aircraft": 50, "steps": 250, "seed": 9, "respawn": False, "queue": 3},
    ),
    (
        "a40_continuous_queue",
        {"k_neighbors": 4, "action_repeat": 5, "max_steps": 300},
        {"airspaces": 2, "aircraft": 40, "steps": 120, "seed": 10, "queue": 2},
    ),
]


def policy(obs: np.ndarray, relative: bool, rng: np.random.Generator) -> np.ndarray:
    """Fly at the goal at full speed, with a random action 30% of the time; reads the last 8 (own) features."""
    own = obs[:, -8:].astype(np.float64)
    heading = own[:, 5] * 2 * math.pi
    to_goal_x, to_goal_y = (own[:, 6], own[:, 7]) if relative else (own[:, 6] - own[:, 0], own[:, 7] - own[:, 1])
    bearing = (np.arctan2(to_goal_y, to_goal_x) - heading + math.pi) % (2 * math.pi) - math.pi
    greedy = 6 + np.where(np.abs(bearing) < math.radians(5), 1, np.where(bearing > 0, 0, 2))
    return np.where(rng.random(len(obs)) < 0.3, rng.integers(9, size=len(obs)), greedy)


def run_vec(kwargs: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any]:
    import warnings

    import freeflight

    n = settings["aircraft"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # respawn=False warns that it is no training env
        venv = freeflight.FreeFlightMultiAgentVecEnv(settings["airspaces"], n, respawn=settings.get("respawn", True), **kwargs)
    relative = kwargs.get("relative_positions", False)
    rng = np.random.default_rng(3000 + settings["seed"])
    streams = _Streams()
    summary = {"dones": 0, "successes": 0, "collisions": 0, "truncations": 0, "env_steps": 0, "scenarios": 0}
    if settings.get("queue"):
        flights = freeflight.multi_agent_flights(settings["queue"], n, base_seed=700 + settings["seed"])
        venv.queue_scenarios(flights, tags=range(len(flights)))
    venv.seed(settings["seed"])
    obs = venv.reset()
    streams.add("obs", obs, np.float32)
    for _ in range(settings["steps"]):
        alive = venv.alive
        obs, rewards, dones, infos = venv.step(policy(obs, relative, rng))
        streams.add("alive", alive, np.uint8)
        streams.add("obs", obs, np.float32)
        streams.add("rewards", rewards, np.float32)
        streams.add("dones", dones, np.uint8)
        streams.add("episode_tags", venv.episode_tags, None)
        for info in infos:
            streams.add_info("info.", info)
        summary["env_steps"] += sum(info["env_steps"] for info in infos)
        summary["dones"] += int(dones.sum())
        summary["successes"] += sum(info["is_success"] for info in infos)
        summary["collisions"] += sum(info["is_collision"] for info in infos)
        summary["truncations"] += sum(info.get("TimeLimit.truncated", False) for info in infos)
    positions = [venv.get_attr("aircraft_positions", [s * n])[0] for s in range(settings["airspaces"])]
    streams.add("aircraft_positions", positions, np.float64)
    for scenario in venv.completed_scenarios:
        streams.add("completed_scenarios", repr(scenario), None)
    summary["scenarios"] = len(venv.completed_scenarios)
    return {"digests": streams.digests(), "summary": summary}


def run_parallel(kwargs: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any]:
    """One PettingZoo env, scenario after scenario: its observations, rewards, endings, infos and largest cluster."""
    import freeflight

    env = freeflight.parallel_env(n_aircraft=settings["aircraft"], **kwargs)
    relative = kwargs.get("relative_positions", False)
    rng = np.random.default_rng(4000 + settings["seed"])
    streams = _Streams()
    observations, _ = env.reset(seed=settings["seed"])
    scenarios = 0
    for _ in range(settings["steps"]):
        agents = list(env.agents)
        actions = policy(np.stack([observations[a] for a in agents]), relative, rng)
        observations, rewards, terminated, truncated, infos = env.step(dict(zip(agents, actions.tolist(), strict=True)))
        for agent in agents:
            streams.add("obs", observations[agent], np.float32)
            streams.add("reward", rewards[agent], np.float64)
            streams.add("ended", [terminated[agent], truncated[agent]], np.uint8)
            streams.add_info("info.", infos[agent])
        streams.add("largest_cluster", env.largest_cluster, np.int64)
        if not env.agents:
            scenarios += 1
            observations, _ = env.reset()
    return {"digests": streams.digests(), "summary": {"scenarios": scenarios}}


def compute() -> dict[str, Any]:
    return {name: {"vec": run_vec(kwargs, s), "parallel": run_parallel(kwargs, s)} for name, kwargs, s in CASES}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite the fixture from the current code")
    args = parser.parse_args()
    text = json.dumps(compute(), indent=1, sort_keys=True)
    if args.write:
        FIXTURE.parent.mkdir(exist_ok=True)
        FIXTURE.write_text(text + "\n")
        print(f"wrote {FIXTURE} ({len(text):,} bytes)")
    else:
        print(text)


if __name__ == "__main__":
    main()
