"""FreeFlight's two headline throughputs in this checkout against another checkout, interleaved in one run.

Measured, random actions, one core: ``gym.make("freeflight/FreeFlight-v0", n_routes=10,
action_repeat=1)`` steps/s (floor 26,000), and ``FreeFlightVecEnv(1024, n_routes=10,
action_repeat=1)`` env-steps/s (target 1,000,000). Each round runs one subprocess per checkout
(``PYTHONPATH=<checkout>:<checkout>/envs``), alternating, so that the load of a shared machine hits
both alike; the table gives medians and the ratio of the medians. Use it before and after a change
to the env, for instance against main:

    python benchmarks/versus_checkout.py --baseline /path/to/main [--repeats 7] [--clock cpu]

``--clock cpu`` times each run by the process's CPU time instead of the wall clock: on a machine whose
cores other jobs share, it counts the work of the env and not the time it waited for a core.

Without ``--baseline`` (as in ``make bench``) it measures this checkout only.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
SINGLE_FLOOR, VEC_TARGET = 26_000.0, 1_000_000.0


CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.process_time}


def measure(clock: str = "wall") -> dict[str, float]:
    """One measurement of both throughputs in this process, with whichever ``freeflight`` is on the path."""
    import env_throughput
    import vec_env_throughput
    from freeflight import FreeFlightVecEnv

    now = CLOCKS[clock]

    def rate(work: Callable[[], int]) -> float:
        start = now()
        units = work()
        return units / (now() - start)

    single = rate(env_throughput.stepper(10, 30_000))
    vec_env = FreeFlightVecEnv(1024, n_routes=10, action_repeat=1)
    vec = rate(vec_env_throughput.stepper(vec_env, 200, 1024, 1))
    return {"single": single, "vec": vec}


def run_in(checkout: pathlib.Path, clock: str) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=f"{checkout}{os.pathsep}{checkout / 'envs'}", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    command = [sys.executable, __file__, "--worker", "--clock", clock]
    out = subprocess.run(command, env=env, cwd=HERE, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=pathlib.Path, help="another checkout (the repository root) to compare with")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall", help="time by the wall clock or by CPU time")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.worker:
        print(json.dumps(measure(args.clock)))
        return
    checkouts = {"this checkout": ROOT}
    if args.baseline is not None:
        if not (args.baseline / "envs" / "freeflight").is_dir():
            parser.error(f"--baseline {args.baseline} holds no envs/freeflight")
        checkouts["baseline"] = args.baseline.resolve()
    results: dict[str, list[dict[str, float]]] = {name: [] for name in checkouts}
    for _ in range(args.repeats):
        for name, path in checkouts.items():
            results[name].append(run_in(path, args.clock))
    medians = {name: {k: statistics.median(r[k] for r in runs) for k in ("single", "vec")} for name, runs in results.items()}
    print(f"FreeFlight throughput, median of {args.repeats} interleaved rounds, one core, {args.clock} clock")
    for name, path in checkouts.items():
        print(f"  {name}: {path}")
    print(f"{'':>16} {'FreeFlight-v0 steps/s':>22} {'VecEnv(1024) env-steps/s':>25}")
    for name in checkouts:
        print(f"{name:>16} {medians[name]['single']:>22,.0f} {medians[name]['vec']:>25,.0f}")
    if "baseline" in medians:
        ratio = {k: medians["this checkout"][k] / medians["baseline"][k] for k in ("single", "vec")}
        print(f"{'ratio':>16} {ratio['single']:>21.2f}x {ratio['vec']:>24.2f}x")
    ours = medians["this checkout"]
    print(
        f"floor {SINGLE_FLOOR:,.0f} steps/s: {'met' if ours['single'] >= SINGLE_FLOOR else 'MISSED'}; "
        f"target {VEC_TARGET:,.0f} env-steps/s: {'met' if ours['vec'] >= VEC_TARGET else 'MISSED'}"
    )


if __name__ == "__main__":
    main()
