"""FreeFlight env steps per second through ``gym.make``, random actions, ``action_repeat=1``.

Prints the median of interleaved repeats for 3, 5, 10 and 25 routes, and the ratio to the
reference env's ~2,600 steps/s (quoted from the issue: it was measured on our 2-core machines, not
in this run; the reference code is not part of this repository).

    python benchmarks/env_throughput.py [--steps 50000] [--repeats 5]
"""

from __future__ import annotations

import argparse

import freeflight  # noqa: F401  (registers the env)
import gymnasium as gym
import numpy as np
from _timing import interleaved_rates, machine, median

REFERENCE_STEPS_PER_SECOND = 2600.0
FLOOR = 10 * REFERENCE_STEPS_PER_SECOND  # at 10 routes


def stepper(n_routes: int, steps: int):
    env = gym.make("freeflight/FreeFlight-v0", n_routes=n_routes, action_repeat=1)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(9, size=steps).tolist()

    def work() -> int:
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return steps

    return work


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    routes = (3, 5, 10, 25)
    results = interleaved_rates({str(n): stepper(n, args.steps) for n in routes}, args.repeats)
    print(f"FreeFlight-v0 env throughput ({machine()}; median of {args.repeats})")
    print(f"{'routes':>6} {'steps/s':>10} {'x reference (2,600/s, quoted)':>30}")
    for n in routes:
        value = median(results[str(n)])
        print(f"{n:>6} {value:>10,.0f} {value / REFERENCE_STEPS_PER_SECOND:>30.1f}")
    headline = median(results["10"])
    print(f"floor: {FLOOR:,.0f} steps/s at 10 routes: {'met' if headline >= FLOOR else 'MISSED'} ({headline:,.0f})")


if __name__ == "__main__":
    main()
