"""FreeFlightMultiAgentVecEnv against the single-agent FreeFlightVecEnv: agent env-steps per second, 1024 rows, one core.

An "agent env-step" is one aircraft flying one simulation step: rows x decisions x ``action_repeat``.
Both envs run 1024 rows with random actions and continuous traffic (the multi-agent env respawns
finished aircraft, the single env resets finished episodes), interleaved in the same run. Each
multi-agent case is set beside the single env whose ownship checks as many other aircraft: n
controlled aircraft (n - 1 others each) plus r routes against n - 1 + r routes.

    python benchmarks/multi_agent_throughput.py [--repeats 5]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch as th
from _timing import interleaved_rates, machine, median
from freeflight import FreeFlightMultiAgentVecEnv, FreeFlightVecEnv

ROWS = 1024
#: agent env-steps/s with 1024 rows (issue 14), at action_repeat 1 and 10 aircraft per airspace.
TARGET = 500_000.0


def stepper(venv, steps: int, action_repeat: int):
    venv.seed(0)
    venv.reset()
    actions = np.random.default_rng(0).integers(9, size=(steps, venv.num_envs))

    def work() -> int:
        for row in actions:
            venv.step(row)
        return steps * venv.num_envs * action_repeat

    return work


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"FreeFlightMultiAgentVecEnv throughput ({machine()}; median of {args.repeats}, interleaved)")
    header = ("aircraft", "routes", "repeat", "rows", "multi agent-steps/s", "single agent-steps/s", "multi/single")
    widths = (8, 6, 6, 5, 20, 21, 12)
    print(" ".join(f"{name:>{width}}" for name, width in zip(header, widths, strict=True)))
    headline = None
    for n_aircraft, routes, repeat in [(10, 0, 1), (8, 0, 1), (8, 0, 5), (16, 0, 1), (20, 0, 1), (8, 10, 1)]:
        airspaces = ROWS // n_aircraft
        multi = FreeFlightMultiAgentVecEnv(airspaces, n_aircraft, n_routes=routes, action_repeat=repeat)
        single = FreeFlightVecEnv(multi.num_envs, n_routes=n_aircraft - 1 + routes, action_repeat=repeat)
        steps = max(20, 100_000 // (multi.num_envs * repeat))
        results = interleaved_rates({"multi": stepper(multi, steps, repeat), "single": stepper(single, steps, repeat)},
                                    args.repeats)  # fmt: skip
        rate_multi, rate_single = median(results["multi"]), median(results["single"])
        row = (n_aircraft, routes, repeat, multi.num_envs)
        print(f"{row[0]:>8} {row[1]:>6} {row[2]:>6} {row[3]:>5} {rate_multi:>20,.0f} {rate_single:>21,.0f} "
              f"{rate_multi / rate_single:>11.2f}x")  # fmt: skip
        if (n_aircraft, routes, repeat) == (10, 0, 1):
            headline = rate_multi
    assert headline is not None
    verdict = "met" if headline >= TARGET else "MISSED"
    print(f"target: {TARGET:,.0f} agent env-steps/s with ~{ROWS} rows (10 aircraft, no routes, action_repeat 1): "
          f"{verdict} ({headline:,.0f})")  # fmt: skip


if __name__ == "__main__":
    main()
