"""FreeFlightVecEnv against SB3's DummyVecEnv of FreeFlightEnv: env steps per second, random actions, one core.

"env-steps" are simulation steps; with ``action_repeat`` r every decision is r env steps. The
DummyVecEnv baseline runs the same number of envs, measured in the same run, interleaved.

    python benchmarks/vec_env_throughput.py [--repeats 3]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch as th
from _timing import interleaved_rates, machine, median
from freeflight import FreeFlightEnv, FreeFlightVecEnv
from stable_baselines3.common.vec_env import DummyVecEnv

TARGET = 1_000_000.0


def stepper(venv, steps: int, n_envs: int, action_repeat: int):
    venv.seed(0)
    venv.reset()
    actions = np.random.default_rng(0).integers(9, size=(steps, n_envs))

    def work() -> int:
        for row in actions:
            venv.step(row)
        return steps * n_envs * action_repeat

    return work


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    th.set_num_threads(1)
    headline = 0.0
    print(f"FreeFlightVecEnv throughput ({machine()}; median of {args.repeats}, interleaved)")
    header = ("n_envs", "routes", "repeat", "vec env-steps/s", "decisions/s", "Dummy env-steps/s", "ratio")
    print(" ".join(f"{name:>{width}}" for name, width in zip(header, (6, 6, 6, 16, 12, 18, 7), strict=True)))
    for n_envs, routes, repeat in [
        (1024, 10, 1),
        (1024, 10, 5),
        (1, 10, 1),
        (16, 10, 1),
        (256, 10, 1),
        (1024, 3, 1),
        (1024, 25, 1),
    ]:
        kwargs = dict(n_routes=routes, action_repeat=repeat)
        vec_steps = max(20, 200_000 // (n_envs * repeat))
        dummy_steps = max(5, 20_000 // (n_envs * repeat))
        works = {
            "vec": stepper(FreeFlightVecEnv(n_envs, **kwargs), vec_steps, n_envs, repeat),
            "dummy": stepper(
                DummyVecEnv([lambda kwargs=kwargs: FreeFlightEnv(**kwargs)] * n_envs), dummy_steps, n_envs, repeat
            ),
        }
        results = interleaved_rates(works, args.repeats)
        vec, dummy = median(results["vec"]), median(results["dummy"])
        print(f"{n_envs:>6} {routes:>6} {repeat:>6} {vec:>16,.0f} {vec / repeat:>12,.0f} {dummy:>18,.0f} {vec / dummy:>6.1f}x")
        if (n_envs, routes, repeat) == (1024, 10, 1):
            headline = vec
    verdict = "met" if headline >= TARGET else "MISSED"
    print(f"target: {TARGET:,.0f} env-steps/s at 1024 envs, 10 routes, action_repeat 1: {verdict} ({headline:,.0f})")


if __name__ == "__main__":
    main()
