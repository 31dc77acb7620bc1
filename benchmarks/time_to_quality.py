"""Time to quality: how soon a recipe gives a safe pilot on FreeFlight, in wall time, CPU time and transitions.

Each model trains with the experiments' settings (hyperparams/safedqn.yml, or dqn.yml for the DQNs:
16 envs, random 3-25 routes, the 3 nearest intruders), with the recipe's changes on top
(``--set n_steps=3``, any constructor argument, values as JSON, and ``n_envs``: the size of the training
VecEnv). Every ``--every`` transitions it
(during one ``learn(--max-timesteps)``, so that the exploration schedule runs over that budget, as
the studies' runs do) is evaluated on the same 200 paired ten-route validation scenarios (seeds 300000+); at the first
point that reaches the quality there (at most 1.5% collisions and at least 98% success), it is also
evaluated on 1000 held-out paired ten-route scenarios (seeds 200000+, the studies' test scenarios),
and it stops at the first point that reaches the quality on those. Wall and CPU time
(``time.process_time``: the work of this process, not the time it waited for a core on a shared
machine) count everything, training and the evaluations; the training's share is given beside it.
The rates are those of the evaluated episodes, so a run stops at a point, not at a converged model.

Models: ``SafeDQN-X`` (the default rule), ``SafeDQN-X-mean`` (the paper's rule), ``DQN-X-dueling``
(SB3's DQN with SafeDQN's dueling head) and ``DQN-X``.

    python benchmarks/time_to_quality.py [--models SafeDQN-X DQN-X-dueling] [--seeds 0 1 2] [--every 50000]
        [--max-timesteps 1600000] [--set n_steps=3 ...] [--json out.json]

It prints one row per run and the medians per model; ``--json`` also writes every evaluation point.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch as th
from _timing import machine, parse_changes
from freeflight import FreeFlightVecEnv, paired_scenarios
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecMonitor

from sb3_safedqn import DuelingDQNPolicy, SafeDQN
from sb3_safedqn.evaluation import evaluate_safety

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.jobs.settings import load_settings  # noqa: E402

#: (validation scenarios, test scenarios): (count, base seed), ten routes each.
VALIDATION = (200, 300_000)
TEST = (1000, 200_000)
#: The quality a run must reach: at most this collision rate, at least this success rate.
MAX_COLLISIONS, MIN_SUCCESS = 0.015, 0.98
MODELS = ("SafeDQN-X", "SafeDQN-X-mean", "DQN-X-dueling", "DQN-X")
#: Envs stepped together in one evaluation.
EVAL_ENVS = 100


def n_envs(changes: dict[str, Any]) -> int:
    """The training envs of a recipe: its ``n_envs`` change, or the settings' (DQN and SafeDQN share them).

    :param changes: the recipe's changes.
    :raises ValueError: for an ``n_envs`` that is not an int >= 1.
    """
    envs = changes.get("n_envs", load_settings("safedqn").n_envs)
    if not isinstance(envs, int) or isinstance(envs, bool) or envs < 1:
        raise ValueError(f"n_envs (the training envs) must be an int >= 1, got {envs!r}")
    return envs


def build(model: str, seed: int, changes: dict[str, Any]) -> Any:
    """The model with the experiments' settings and the recipe's ``changes`` (constructor arguments, and
    ``n_envs``, the training VecEnv's size), on its training envs."""
    settings = load_settings("dqn" if model.startswith("DQN") else "safedqn")
    env = VecMonitor(FreeFlightVecEnv(n_envs(changes), n_routes=(3, 25), **settings.env_kwargs))
    kwargs = {**settings.model_kwargs(), **{key: value for key, value in changes.items() if key != "n_envs"}}
    if model == "SafeDQN-X-mean":
        kwargs.setdefault("safety_threshold", "mean")
    if model.startswith("SafeDQN"):
        return SafeDQN(settings.policy, env, seed=seed, device="cpu", **kwargs)
    policy = DuelingDQNPolicy if model == "DQN-X-dueling" else settings.policy
    return DQN(policy, env, seed=seed, device="cpu", **kwargs)


def meets(metrics: Any) -> bool:
    return metrics.collision_rate <= MAX_COLLISIONS and metrics.success_rate >= MIN_SUCCESS


def evaluation_env() -> FreeFlightVecEnv:
    """The env the scenarios are flown in: the training observation with the env's default reward."""
    return FreeFlightVecEnv(EVAL_ENVS, **load_settings("safedqn").eval_env_kwargs)


def scenario_set(which: tuple[int, int], count: int | None = None) -> list[tuple[int, dict[str, Any]]]:
    """The first ``count`` (default: all) of the ten-route scenarios :data:`VALIDATION` or :data:`TEST`."""
    return paired_scenarios(which[0] if count is None else count, n_routes=10, base_seed=which[1])


class QualityCheck(BaseCallback):
    """Every ``every`` transitions: evaluate on the validation scenarios and, where they meet the quality,
    on the held-out ones; stop training at the first point the held-out ones meet it."""

    def __init__(self, every: int, label: str) -> None:
        super().__init__()
        self.every, self.label = every, label
        self.validation_env, self.test_env = evaluation_env(), evaluation_env()
        self.validation, self.test = scenario_set(VALIDATION), scenario_set(TEST)
        self.points: list[dict[str, Any]] = []
        self.reached: int | None = None
        self.eval_wall = self.eval_cpu = 0.0

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every:
            return True
        wall, cpu = time.perf_counter(), time.process_time()
        val = evaluate_safety(self.model, self.validation_env, scenarios=self.validation)
        point: dict[str, Any] = {"timesteps": self.num_timesteps, "validation": val.as_dict()}
        if meets(val):
            held_out = evaluate_safety(self.model, self.test_env, scenarios=self.test)
            point["test"] = held_out.as_dict()
            if meets(held_out):
                self.reached = self.num_timesteps
        self.points.append(point)
        self.eval_wall += time.perf_counter() - wall
        self.eval_cpu += time.process_time() - cpu
        print(
            f"  [{self.label}] {self.num_timesteps:,}: validation {_rates(point['validation'])}"
            + (f"; held out {_rates(point['test'])}" if "test" in point else ""),
            flush=True,
        )
        return self.reached is None


def time_to_quality(model_name: str, seed: int, changes: dict[str, Any], every: int, max_timesteps: int) -> dict[str, Any]:
    """Train for up to ``max_timesteps`` (the budget its schedules run over), stopping at the first point
    where the held-out scenarios meet the quality; the run's record."""
    wall, cpu = time.perf_counter(), time.process_time()
    model = build(model_name, seed, changes)
    check = QualityCheck(every, f"{model_name} seed {seed}")
    model.learn(max_timesteps, callback=check)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {
        "model": model_name,
        "seed": seed,
        "changes": changes,
        "reached": check.reached,
        "transitions": model.num_timesteps,
        "wall_s": wall,
        "cpu_s": cpu,
        "train_wall_s": wall - check.eval_wall,
        "train_cpu_s": cpu - check.eval_cpu,
        "points": check.points,
    }


def _rates(metrics: dict[str, Any]) -> str:
    return f"{100 * metrics['collision_rate']:.1f}% collisions, {100 * metrics['success_rate']:.1f}% success"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", choices=MODELS, default=["SafeDQN-X", "DQN-X-dueling"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--every", type=int, default=50_000, help="transitions between evaluations (a multiple of n_envs)")
    parser.add_argument("--max-timesteps", type=int, default=1_600_000, help="give up after this many transitions")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON", help="the recipe's changes to the settings")
    parser.add_argument("--json", default=None, help="also write every run's record here")
    args = parser.parse_args()
    changes = parse_changes(args.set)
    try:
        envs = n_envs(changes)
    except ValueError as error:
        parser.error(f"--set {error}")
    if args.every <= 0 or args.every % envs:
        parser.error(f"--every must be a positive multiple of the {envs} training envs, got {args.every}")
    if args.max_timesteps < args.every:
        parser.error(f"--max-timesteps ({args.max_timesteps}) must be at least --every ({args.every})")
    th.set_num_threads(1)
    print(f"time to quality ({machine()}); recipe changes: {changes or 'none'}", flush=True)
    runs = [time_to_quality(m, s, changes, args.every, args.max_timesteps) for m in args.models for s in args.seeds]
    print("\nmodel | seed | reached at | wall min | CPU min | of which training (CPU min)")
    for r in runs:
        reached = "not reached" if r["reached"] is None else f"{r['reached']:,}"
        minutes = " | ".join(f"{r[key] / 60:.1f}" for key in ("wall_s", "cpu_s", "train_cpu_s"))
        print(f"{r['model']} | {r['seed']} | {reached} | {minutes}")
    for model in args.models:
        mine = [r for r in runs if r["model"] == model and r["reached"] is not None]
        if mine:
            print(
                f"{model}: median over the {len(mine)} of {len(args.seeds)} seeds that reached it: "
                f"{statistics.median(r['reached'] for r in mine):,.0f} transitions, "
                f"{statistics.median(r['cpu_s'] for r in mine) / 60:.1f} CPU min, "
                f"{statistics.median(r['wall_s'] for r in mine) / 60:.1f} wall min"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(runs, indent=1))


if __name__ == "__main__":
    main()
