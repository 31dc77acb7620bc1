"""Ways to build the 1024 per-env info dicts of one FreeFlightVecEnv step, timed side by side.

SB3's VecEnv API wants one dict per env and step, and building them is a large part of a batched
step. Every candidate builds the same dicts (checked); the table gives the median time per step and
the ratio to a dict literal per row (what FreeFlightVecEnv did before the core refactor).
``freeflight.info.InfoBuilder`` is the "template copy" row.

    python benchmarks/info_dicts.py [--envs 1024] [--repeats 7]
"""

from __future__ import annotations

import argparse
import timeit

import numpy as np
from _timing import machine, median
from freeflight.info import INFO_KEYS, InfoBuilder
from freeflight.rules import DecisionResult


def decision(n: int, rng: np.random.Generator) -> tuple[DecisionResult, np.ndarray, np.ndarray, np.ndarray]:
    """A decision of the common case for most rows, with a few conflicts and collisions, as a random policy meets them."""
    conflict_steps = (rng.random(n) < 0.03).astype(np.int64)
    collided = rng.random(n) < 0.002
    irregular = (conflict_steps > 0) | collided
    safety = -0.5 * conflict_steps - 1.0 * collided
    goal = np.where(irregular, 0.0, -0.0001)
    result = DecisionResult(goal, safety, collided, np.zeros(n, bool), conflict_steps, np.ones(n, np.int64), collided,
                            np.zeros(n, bool), irregular)  # fmt: skip
    return result, rng.integers(0, 1000, n), rng.random(n) * 800, rng.random(n) * 800


def literal(result: DecisionResult, steps: np.ndarray, goal: np.ndarray, near: np.ndarray, routes: list[int]) -> list:
    columns = zip(
        result.safety_part.tolist(), result.goal_part.tolist(), result.collided.tolist(), result.reached.tolist(),
        result.conflict_steps.tolist(), result.env_steps.tolist(), steps.tolist(), goal.tolist(), near.tolist(), routes,
        strict=True,
    )  # fmt: skip
    return [
        {"safety_reward": s, "goal_reward": g, "is_collision": c, "is_conflict": k > 0, "is_success": r,
         "conflict_steps": k, "env_steps": e, "episode_env_steps": t, "goal_distance": d, "intruder_distance": m,
         "n_routes": nr}  # fmt: skip
        for s, g, c, r, k, e, t, d, m, nr in columns
    ]


def zipped(result: DecisionResult, steps: np.ndarray, goal: np.ndarray, near: np.ndarray, routes: list[int]) -> list:
    columns = zip(
        result.safety_part.tolist(), result.goal_part.tolist(), result.collided.tolist(),
        (result.conflict_steps > 0).tolist(), result.reached.tolist(), result.conflict_steps.tolist(),
        result.env_steps.tolist(), steps.tolist(), goal.tolist(), near.tolist(), routes, strict=True,
    )  # fmt: skip
    return [dict(zip(INFO_KEYS, row, strict=True)) for row in columns]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    n = args.envs
    result, steps, goal, near = decision(n, np.random.default_rng(0))
    routes = [10] * n
    builder = InfoBuilder(n, -0.0001, 1, shaped=False)
    for row in range(n):
        builder.set_route_count(row, 10)
    candidates = {
        "dict literal per row": lambda: literal(result, steps, goal, near, routes),
        "dict(zip(keys, row))": lambda: zipped(result, steps, goal, near, routes),
        "template copy (InfoBuilder)": lambda: builder.build(result, steps, goal, near),
    }
    expected = candidates["dict literal per row"]()
    for name, build in candidates.items():
        got = build()
        assert got == expected and all(list(a) == list(b) for a, b in zip(got, expected, strict=True)), name
    number = max(1, 20_000 // n)
    times = {name: [] for name in candidates}
    for _ in range(args.repeats):
        for name, build in candidates.items():
            times[name].append(timeit.timeit(build, number=number) / number)
    base = median(times["dict literal per row"])
    print(f"Info dicts for {n} envs per step ({machine()}; median of {args.repeats}, interleaved)")
    print(f"{'strategy':>28} {'ms/step':>8} {'x literal':>10}")
    for name in candidates:
        value = median(times[name])
        print(f"{name:>28} {value * 1e3:>8.3f} {value / base:>10.2f}")


if __name__ == "__main__":
    main()
