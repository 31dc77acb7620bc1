"""Golden trajectories of FreeFlightEnv and FreeFlightVecEnv: compact digests of long seeded runs.

The fixture ``tests/data/freeflight_golden.json`` was written from the code as it stood before the
FreeFlight core refactor (commit 93accd0); ``tests/test_freeflight_golden.py`` replays every case and
compares. Each run goes through terminations, truncations and auto-resets under a seeded policy
that mixes goal seeking (so episodes also succeed) with random actions. It uses the public API
only, so it runs unchanged on the old and the new code.

Every stream is digested on its own (sha256 of the exact bytes, 16 hex digits), so a mismatch
names the stream; ``summary`` holds a few raw figures for a readable diff.

    python -m tests.freeflight_golden            # print the digests of the current code
    python -m tests.freeflight_golden --write    # rewrite the fixture (only on purpose!)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import pathlib
from typing import Any

import numpy as np

FIXTURE = pathlib.Path(__file__).parent / "data" / "freeflight_golden.json"

#: (name, env kwargs, run settings). ``decisions``: single-env steps; ``vec_steps`` x ``n_envs``: vec env steps.
CASES: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
    ("default", {}, {"seed": 0, "decisions": 500}),
    ("r1_k1_repeat1", {"n_routes": 1, "k_neighbors": 1, "action_repeat": 1, "max_steps": 300}, {"seed": 1, "decisions": 900}),
    ("r1_k5_relative", {"n_routes": 1, "k_neighbors": 5, "relative_positions": True, "action_repeat": 2}, {"seed": 2}),
    ("r3_k4_noise0", {"n_routes": 3, "k_neighbors": 4, "noise": 0.0}, {"seed": 3}),
    ("r10_k2_progress", {"n_routes": 10, "k_neighbors": 2, "progress_reward": 1.0, "conflict_penalty": -0.1}, {"seed": 4}),
    (
        "r25_k5_relative_progress",
        {
            "n_routes": 25,
            "k_neighbors": 5,
            "relative_positions": True,
            "progress_reward": 1.0,
            "action_repeat": 2,
            "max_steps": 80,
        },
        {"seed": 5},
    ),
    ("range_1_3_repeat1", {"n_routes": (1, 3), "action_repeat": 1, "max_steps": 60}, {"seed": 6}),
    (
        "train_settings",
        {"n_routes": (3, 25), "relative_positions": True, "progress_reward": 1.0, "conflict_penalty": -0.1},
        {"seed": 7},
    ),
    ("global_1", {"n_routes": 1, "observation": "global", "action_repeat": 2}, {"seed": 8}),
    (
        "global_10_relative_noise0",
        {
            "n_routes": 10,
            "observation": "global",
            "relative_positions": True,
            "noise": 0.0,
            "action_repeat": 1,
            "max_steps": 100,
        },
        {"seed": 9},
    ),
    ("global_25_progress", {"n_routes": 25, "observation": "global", "progress_reward": 1.0}, {"seed": 10}),
    ("random_routes", {"random_routes": True, "route_seed": 3, "n_routes": (3, 10), "action_repeat": 2}, {"seed": 11}),
    (
        "custom_rewards",
        {
            "goal_reward": 2.0,
            "collision_penalty": -3.0,
            "conflict_penalty": -0.25,
            "step_penalty": -0.01,
            "noise": 0.5,
            "action_repeat": 3,
            "max_steps": 45,
            "k_neighbors": 2,
        },
        {"seed": 12},
    ),
    ("truncate_mid_repeat", {"n_routes": 10, "max_steps": 23}, {"seed": 13}),
    ("r25_k3_route_seed", {"n_routes": 25, "route_seed": 5, "progress_reward": 0.5}, {"seed": 14}),
]

#: Reset options that the single-env runs cycle through (None: plain unseeded auto-reset). "knn" only.
SINGLE_OPTIONS = [None, {"n_routes": 7}, None, {"n_routes": 1}, {"n_routes": 25}]
#: Hand-placed scenarios the single-env runs also play (a head-on collision, a conflict, a goal just ahead).
PLACED_OPTIONS = [
    {
        "routes": [[[790, 400], [10, 400]]],
        "intruder_positions": [[430, 400]],
        "ownship_position": [400, 400],
        "ownship_heading": 0.0,
        "goal": [700, 700],
    },
    {
        "routes": [[[10, 410], [790, 410]], [[400, 10], [400, 790]]],
        "intruder_positions": [[100, 410], [400, 20]],
        "ownship_position": [100, 400],
        "ownship_heading": 0.0,
        "ownship_speed": 65 / 30,
        "goal": [700, 400],
    },
    {"ownship_position": [400, 400], "ownship_heading": 1.0, "goal": [410, 420]},
]


#: Streams that are also digested rounded to float32, to tell a last-bit difference from a real one:
#: FreeFlightEnv measures the goal distance with math.hypot and FreeFlightVecEnv with np.hypot, which
#: differ in the last bit in about 0.5% of steps (see freeflight.backend).
ROUNDED_STREAMS = {"reward", "info.goal_reward", "info.goal_distance", "reset_info.goal_distance"}


def digest(values: Any, dtype: Any) -> str:
    array = np.ascontiguousarray(np.asarray(values, dtype=dtype))
    return hashlib.sha256(array.tobytes()).hexdigest()[:16]


def policy(obs: np.ndarray, n_observed: int, relative: bool, rng: np.random.Generator) -> np.ndarray:
    """Fly at the goal at full speed, with a random action 35% of the time. ``obs`` is (n, 4m + 8)."""
    own = obs[:, 4 * n_observed :].astype(np.float64)
    heading = own[:, 5] * 2 * math.pi
    to_goal_x, to_goal_y = (own[:, 6], own[:, 7]) if relative else (own[:, 6] - own[:, 0], own[:, 7] - own[:, 1])
    bearing = (np.arctan2(to_goal_y, to_goal_x) - heading + math.pi) % (2 * math.pi) - math.pi
    turn = np.where(np.abs(bearing) < math.radians(5), 1, np.where(bearing > 0, 0, 2))
    greedy = 6 + turn
    explore = rng.random(len(obs)) < 0.35
    return np.where(explore, rng.integers(9, size=len(obs)), greedy)


def _n_observed(kwargs: dict[str, Any]) -> int:
    return kwargs["n_routes"] if kwargs.get("observation") == "global" else kwargs.get("k_neighbors", 3)


class _Streams:
    """Values appended step by step, digested at the end."""

    def __init__(self) -> None:
        self.values: dict[str, list[Any]] = {}
        self.dtypes: dict[str, Any] = {}

    def add(self, name: str, value: Any, dtype: Any) -> None:
        self.values.setdefault(name, []).append(value)
        self.dtypes[name] = dtype

    def add_info(self, prefix: str, info: dict[str, Any]) -> None:
        self.add(prefix + "keys", "|".join(f"{key}:{type(value).__name__}" for key, value in info.items()), None)
        for key, value in info.items():
            if isinstance(value, np.ndarray):
                self.add(f"{prefix}{key}", value, np.float32)
            elif isinstance(value, (bool, np.bool_)):
                self.add(f"{prefix}{key}", value, np.uint8)
            elif isinstance(value, (int, np.integer)):
                self.add(f"{prefix}{key}", value, np.int64)
            else:
                self.add(f"{prefix}{key}", value, np.float64)

    def digests(self) -> dict[str, str]:
        out = {}
        for name, values in sorted(self.values.items()):
            if self.dtypes[name] is None:
                out[name] = hashlib.sha256("\n".join(map(str, values)).encode()).hexdigest()[:16]
            else:
                array = np.concatenate([np.ravel(np.asarray(v, self.dtypes[name])) for v in values])
                out[name] = digest(array, self.dtypes[name])
                if name in ROUNDED_STREAMS:
                    out[name + ":float32"] = digest(array, np.float32)
        return out


def run_single(kwargs: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any]:
    from freeflight import FreeFlightEnv

    env = FreeFlightEnv(**kwargs)
    m, relative = _n_observed(kwargs), kwargs.get("relative_positions", False)
    knn = kwargs.get("observation", "knn") == "knn"
    rng = np.random.default_rng(1000 + settings["seed"])
    streams = _Streams()
    summary = {"episodes": 0, "successes": 0, "collisions": 0, "truncations": 0, "env_steps": 0, "return": 0.0}
    resets = 0

    def reset(seed: int | None, options: dict[str, Any] | None) -> np.ndarray:
        obs, info = env.reset(seed=seed, options=options)
        streams.add("obs", obs, np.float32)
        streams.add_info("reset_info.", info)
        record_state()
        return obs

    def record_state() -> None:
        state = env.ownship_state
        streams.add("ownship_state", [state["x"], state["y"], state["speed"], state["heading"]], np.float64)
        streams.add("intruder_positions", env.intruder_positions, np.float64)
        streams.add("goal", env.goal, np.float64)
        streams.add("ownship_steps", env.ownship_steps, np.int64)

    obs = reset(settings["seed"], None)
    placed = list(PLACED_OPTIONS) if knn else []
    for _ in range(settings.get("decisions", 300)):
        action = int(policy(obs[None], m, relative, rng)[0])
        obs, reward, terminated, truncated, info = env.step(action)
        streams.add("obs", obs, np.float32)
        streams.add("reward", reward, np.float64)
        streams.add("reward_type", type(reward).__name__, None)
        streams.add("terminated_truncated", [terminated, truncated], np.uint8)
        streams.add_info("info.", info)
        record_state()
        summary["env_steps"] += info["env_steps"]
        summary["return"] += reward
        if terminated or truncated:
            summary["episodes"] += 1
            summary["successes"] += int(info["is_success"])
            summary["collisions"] += int(info["is_collision"])
            summary["truncations"] += int(truncated)
            streams.add("trail", env.trail, np.float64)
            streams.add("corner", env.scenario.corner, np.int64)
            resets += 1
            if placed and resets % 3 == 0:
                obs = reset(settings["seed"] + resets, placed.pop(0))
            elif resets % 4 == 0:
                obs = reset(settings["seed"] + 100 + resets, SINGLE_OPTIONS[resets % len(SINGLE_OPTIONS)] if knn else None)
            else:
                obs = reset(None, SINGLE_OPTIONS[resets % len(SINGLE_OPTIONS)] if knn else None)
    summary["return"] = repr(summary["return"])
    return {"digests": streams.digests(), "summary": summary}


def run_vec(kwargs: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any]:
    from freeflight import FreeFlightVecEnv

    n_envs = settings.get("n_envs", 6)
    venv = FreeFlightVecEnv(n_envs, **kwargs)
    m, relative = _n_observed(kwargs), kwargs.get("relative_positions", False)
    knn = kwargs.get("observation", "knn") == "knn"
    rng = np.random.default_rng(2000 + settings["seed"])
    streams = _Streams()
    summary = {"dones": 0, "successes": 0, "collisions": 0, "truncations": 0, "env_steps": 0, "return": 0.0}
    venv.seed(settings["seed"])
    obs = venv.reset()
    streams.add("obs", obs, np.float32)
    high = kwargs.get("n_routes", (3, 25))
    high = high if isinstance(high, int) else high[1]
    for step in range(settings.get("vec_steps", 250)):
        if step == 40:  # a queue of scenarios, some with a route count of their own, taken by the coming resets
            options = [{"n_routes": min(high, 2 + i)} if knn and i % 2 else None for i in range(5)]
            venv.queue_scenarios([(500 + i, o) for i, o in enumerate(options)], tags=[f"q{i}" for i in range(5)])
        if step == 150 and venv.queued:
            venv.clear_queue()
        actions = policy(obs, m, relative, rng)
        obs, rewards, dones, infos = venv.step(actions)
        streams.add("obs", obs, np.float32)
        streams.add("rewards", rewards, np.float32)
        streams.add("rewards_dtype", rewards.dtype, None)
        streams.add("dones", dones, np.uint8)
        streams.add("episode_seeds", [-1 if s is None else s for s in venv.episode_seeds], np.int64)
        streams.add("episode_tags", venv.episode_tags, None)
        streams.add("queued", venv.queued, np.int64)
        for info in infos:
            streams.add_info("info.", info)
        summary["env_steps"] += sum(info["env_steps"] for info in infos)
        summary["return"] += float(rewards.astype(np.float64).sum())
        summary["dones"] += int(dones.sum())
        summary["successes"] += sum(info["is_success"] for info in infos)
        summary["collisions"] += sum(info["is_collision"] for info in infos)
        summary["truncations"] += sum(info.get("TimeLimit.truncated", False) for info in infos)
    summary["return"] = repr(summary["return"])
    return {"digests": streams.digests(), "summary": summary}


def compute() -> dict[str, Any]:
    return {name: {"single": run_single(kwargs, s), "vec": run_vec(kwargs, s)} for name, kwargs, s in CASES}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite the fixture from the current code")
    args = parser.parse_args()
    result = compute()
    text = json.dumps(result, indent=1, sort_keys=True)
    if args.write:
        FIXTURE.parent.mkdir(exist_ok=True)
        FIXTURE.write_text(text + "\n")
        print(f"wrote {FIXTURE} ({len(text):,} bytes)")
    else:
        print(text)


if __name__ == "__main__":
    main()
