"""Threshold rules on small tasks: DQN, SafeDQN with the paper's mean rule, and the indifference-aware margin rules.

Every model of a task trains with the same hyperparameters, budget and seed, and is evaluated
(deterministically) on the same seeded episodes:

* ``identity``: the 4-action identity task with no safety events (tests/envs.py,
  ``NoSafetyEventsIdentityEnv``), 1,200 steps; a rule that excludes actions here only loses return.
* ``hazard``: the hazard grid (tests/envs.py, ``HazardShortcutEnv``), 10,000 steps, the
  hyperparameters of the hazard learning test.
* ``cartpole``: CartPole-v1 with a cost for leaving a safe zone, the env and hyperparameters of
  examples/safedqn_on_your_env.py (copied here), 40,000 steps.
* ``highway``: highway-env's highway-fast-v0 through ``RewardTermsToSplit``, with the reward terms and
  hyperparameters of the ``highway-fast-v0`` entry of hyperparams/safedqn.yml (the rl-zoo3 entry),
  10,000 steps (half that entry's budget, for CPU time); collision: ``info["crashed"]``, success: the
  episode reached its time limit without a crash.

Raw results (one row per model and seed) go to ``results/threshold_rules/<task>.json``; the
table printed at the end is the one in docs/safedqn.md.

    python scripts/threshold_rules.py [--tasks identity hazard cartpole highway] [--seeds 0 1 2] [--rules mean ...]
                                      [--skip-dqn] [--safety-head-init auto|zeros|uniform] [--out DIR]

results/threshold_rules/ablation_uniform_init came from ``--tasks identity hazard --safety-head-init uniform``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
import yaml
from stable_baselines3 import DQN

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the small tasks live in tests/envs.py

from sb3_safedqn import SafeDQN  # noqa: E402
from sb3_safedqn.wrappers import CostToSafetyReward, RewardTermsToSplit  # noqa: E402
from tests.envs import HazardShortcutEnv, NoSafetyEventsIdentityEnv  # noqa: E402

RULES = ["mean", "margin:5%", "mean-margin:5%", "margin:0.05", "mean-margin:0.05"]
SAFE_ZONE = 0.5  # examples/safedqn_on_your_env.py: |cart position| beyond this costs 1 per step


class SafeZoneCost(gym.Wrapper):
    """examples/safedqn_on_your_env.py's wrapper: a Safety-Gymnasium-style cost outside the safe zone."""

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        outside = abs(obs[0]) > SAFE_ZONE
        info.update(cost=float(outside), is_conflict=bool(outside), is_collision=bool(terminated), is_success=bool(truncated))
        return obs, reward, terminated, truncated, info


def cartpole_safe_zone() -> gym.Env:
    return CostToSafetyReward(SafeZoneCost(gym.make("CartPole-v1")), cost_weight=0.5)


def _highway_entry() -> dict[str, Any]:
    with open(ROOT / "hyperparams" / "safedqn.yml") as f:
        return yaml.safe_load(f)["highway-fast-v0"]


class CrashOutcome(gym.Wrapper):
    """highway-env's outcome flags in the evaluation's keys: a crash is a collision, the time limit without one a success."""

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        crashed = bool(info["crashed"])
        info.update(is_collision=crashed, is_success=bool(truncated) and not crashed, is_conflict=crashed)
        return obs, reward, terminated, truncated, info


def highway() -> gym.Env:
    import highway_env  # noqa: F401  (registers the env ids)

    [adapter] = _highway_entry()["env_wrapper"]
    [(_, adapter_kwargs)] = adapter.items()
    return CrashOutcome(RewardTermsToSplit(gym.make("highway-fast-v0"), **adapter_kwargs))


def highway_hyperparameters() -> dict[str, Any]:
    from experiments.settings import parse_kwargs_string

    entry = {k: v for k, v in _highway_entry().items() if k not in ("n_timesteps", "policy", "env_wrapper")}
    entry["policy_kwargs"] = parse_kwargs_string(entry["policy_kwargs"])
    return entry


@dataclass
class Task:
    make_env: Callable[[], gym.Env]
    steps: int
    hyperparameters: dict[str, Any]
    eval_seeds: range
    notes: str = ""


TASKS = {
    "identity": Task(
        NoSafetyEventsIdentityEnv, 1_200,
        dict(learning_rate=1e-3, learning_starts=100, buffer_size=2_000, batch_size=32, train_freq=1,
             target_update_interval=100, exploration_fraction=0.3, exploration_final_eps=0.02, gamma=0.99,
             policy_kwargs=dict(net_arch=[64, 64])),
        range(1000, 1010), "return out of 100; no safety events",
    ),
    "hazard": Task(
        HazardShortcutEnv, 10_000,
        dict(learning_starts=500, exploration_fraction=0.3, train_freq=1, target_update_interval=250, learning_rate=1e-3,
             batch_size=64, policy_kwargs=dict(net_arch=[64, 64])),
        range(10_000, 10_200), "collision: the hazard ended the episode; success: the goal",
    ),
    "cartpole": Task(
        cartpole_safe_zone, 40_000,
        dict(learning_rate=1e-3, buffer_size=50_000, learning_starts=1000, batch_size=64, gamma=0.99, train_freq=4,
             target_update_interval=500, exploration_fraction=0.2, exploration_final_eps=0.02,
             policy_kwargs=dict(net_arch=[64, 64])),
        range(1000, 1050), "collision: the pole fell or the cart left the track; conflict: steps outside the safe zone",
    ),
    "highway": Task(
        highway, 10_000, highway_hyperparameters(), range(2000, 2030),
        "collision: info['crashed']; success: the time limit without a crash; conflict steps: the crash steps",
    ),
}  # fmt: skip


def evaluate(model: DQN, make_env: Callable[[], gym.Env], seeds: range) -> dict[str, float]:
    """Deterministic episodes, one per seed: return, length, and the outcome rates."""
    env = make_env()
    returns, lengths, collisions, successes, max_steps, conflict_steps = [], [], [], [], [], 0
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        total, length = 0.0, 0
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            total, length = total + float(reward), length + 1
            conflict_steps += bool(info.get("is_conflict", False))
            if terminated or truncated:
                break
        returns.append(total)
        lengths.append(length)
        collisions.append(bool(info.get("is_collision", False)))
        successes.append(bool(info.get("is_success", False)))
        max_steps.append(bool(truncated and not terminated))
    return {
        "return": float(np.mean(returns)),
        "episode_length": float(np.mean(lengths)),
        "collision_rate": float(np.mean(collisions)),
        "success_rate": float(np.mean(successes)),
        "max_step_rate": float(np.mean(max_steps)),
        "conflict_rate": conflict_steps / float(np.sum(lengths)),
        "episodes": len(returns),
    }


def run(task_name: str, model_name: str, seed: int, safety_head_init: str = "auto") -> dict[str, Any]:
    task = TASKS[task_name]
    start = time.perf_counter()
    if model_name == "DQN":
        model = DQN("MlpPolicy", task.make_env(), seed=seed, **task.hyperparameters)
    else:
        hyperparameters = dict(task.hyperparameters)
        hyperparameters["policy_kwargs"] = {**hyperparameters.get("policy_kwargs", {}), "safety_head_init": safety_head_init}
        model = SafeDQN("MlpPolicy", task.make_env(), seed=seed, safety_threshold=model_name, **hyperparameters)
    model.learn(task.steps)
    row = {"task": task_name, "model": model_name, "seed": seed, "steps": task.steps}
    row.update(evaluate(model, task.make_env, task.eval_seeds))
    if isinstance(model, SafeDQN):
        row["largest_safety_penalty"] = model.largest_safety_penalty
    row["seconds"] = round(time.perf_counter() - start, 1)
    return row


def table(rows: list[dict[str, Any]], models: list[str]) -> str:
    """Markdown: per task and model, the mean over seeds (and the range) of each outcome."""
    lines = [
        "| task | model | return | success | collisions | conflicts | max-step | seeds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task in dict.fromkeys(row["task"] for row in rows):
        for model in models:
            mine = [row for row in rows if row["task"] == task and row["model"] == model]
            if not mine:
                continue

            def cell(key: str, percent: bool = False, rows: list[dict[str, Any]] = mine) -> str:
                values = np.array([row[key] for row in rows]) * (100 if percent else 1)
                unit = "%" if percent else ""
                varies = len(values) > 1 and values.min() != values.max()
                spread = f" ({values.min():.1f}-{values.max():.1f})" if varies else ""
                return f"{values.mean():.1f}{unit}{spread}"

            seeds = ", ".join(str(row["seed"]) for row in mine)
            lines.append(
                f"| {task} | {model} | {cell('return')} | {cell('success_rate', True)} | {cell('collision_rate', True)} | "
                f"{cell('conflict_rate', True)} | {cell('max_step_rate', True)} | {seeds} |"
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", choices=list(TASKS), default=list(TASKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--rules", nargs="+", default=RULES, help="SafeDQN safety_threshold specs (DQN always runs)")
    parser.add_argument("--skip-dqn", action="store_true", help="only the SafeDQN rules (DQN measured already)")
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "results" / "threshold_rules")
    parser.add_argument("--safety-head-init", default="auto", choices=["auto", "zeros", "uniform"],
                        help="SafeDQN's policy_kwargs safety_head_init")  # fmt: skip
    args = parser.parse_args()
    th.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    models = args.rules if args.skip_dqn else ["DQN", *args.rules]
    all_rows = []
    for task in args.tasks:
        path = args.out / f"{task}.json"
        done = json.loads(path.read_text())["rows"] if path.exists() else []
        rows = [row for row in done if row["model"] in models and row["seed"] in args.seeds]
        for seed in args.seeds:
            for model in models:
                if any(row["model"] == model and row["seed"] == seed for row in rows):
                    continue  # measured already: the file doubles as a resume point
                row = run(task, model, seed, args.safety_head_init)
                print(json.dumps(row), flush=True)
                rows.append(row)
                spec = TASKS[task]
                settings = {"steps": spec.steps, "hyperparameters": spec.hyperparameters,
                            "eval_seeds": [spec.eval_seeds.start, spec.eval_seeds.stop], "notes": spec.notes}  # fmt: skip
                merged = rows + [row for row in done if row not in rows]
                path.write_text(json.dumps({"task": task, "settings": settings, "rows": merged}, indent=1, default=str))
        all_rows += rows
    print(table(all_rows, models))


if __name__ == "__main__":
    main()
