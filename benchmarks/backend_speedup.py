"""The Ray backend against the local backend on the same jobs, on this machine.

Each round runs the same small set of FreeFlight jobs (SafeDQN-X and DQN-X training runs, then
their evaluations) through ``LocalBackend(processes=N)`` and through ``RayBackend`` on a local Ray
of N CPUs, each into a fresh results folder, the two interleaved round by round. It prints the
medians of: the backend's start (the pool is started by its first job, so it counts 0 there; Ray's
``ray.init``), the jobs' wall time, and the CPU time of the jobs, and the ratio local / Ray of the
wall times (above 1: Ray is faster). On one machine both run N jobs at a time, so the ratio shows
Ray's overhead; its gain is on more machines (docs/scaling.md).

    python benchmarks/backend_speedup.py       # 4 runs of 16,384 transitions, 3 rounds: a few minutes on 2 cores
    python benchmarks/backend_speedup.py --timesteps 65536 --runs 8 --rounds 3
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parents[1] / "envs")]

from _timing import machine, median  # noqa: E402

from experiments.jobs.runner import LocalBackend, RayBackend  # noqa: E402
from experiments.jobs.specs import ScenarioSet, evaluation_of, training_spec  # noqa: E402
from experiments.studies import common  # noqa: E402


def jobs(timesteps: int, runs: int, scenarios: int) -> list:
    """``runs`` training specs (SafeDQN-X and DQN-X, alternately, over seeds), evaluated twice at the end."""
    validation = ScenarioSet(scenarios, 10, common.VALIDATION_BASE_SEED)
    specs = []
    for i in range(runs):
        model = ("SafeDQN-X", "DQN-X")[i % 2]
        definition = common.MODELS[model]
        specs.append(
            training_spec(
                f"{model}-seed{i // 2}",
                definition.algorithm,
                timesteps,
                i // 2,
                validation,
                timesteps // 2,
                env_kwargs=definition.env_kwargs,
                hyperparameters=definition.hyperparameters,
            )  # fmt: skip
        )
    return specs


def one_round(backend_name: str, processes: int, specs: list, scenarios: int) -> dict[str, float]:
    folder = tempfile.mkdtemp(prefix=f"backend-{backend_name}-")
    try:
        started = time.perf_counter()
        if backend_name == "local":
            backend: LocalBackend | RayBackend = LocalBackend(processes, progress=False)
        else:
            backend = RayBackend(num_cpus=processes, progress=False)
        ready = time.perf_counter()
        with backend:
            runs = backend.run(specs, folder, "training")
            tests = [
                evaluation_of(run, routes, ScenarioSet(scenarios, routes, common.TABLE_BASE_SEEDS[routes]))
                for run in runs
                for routes in (5, 10)
            ]
            backend.run(tests, folder, "evaluation")
            done = time.perf_counter()
            cpu = backend.job_cpu_seconds
        return {"start": ready - started, "jobs": done - ready, "cpu": cpu}
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=16_384, help="training transitions per run")
    parser.add_argument("--runs", type=int, default=4, help="training runs (each also evaluated on 5 and 10 routes)")
    parser.add_argument("--scenarios", type=int, default=20, help="validation and evaluation scenarios")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; medians are quoted")
    parser.add_argument("--processes", type=int, default=os.cpu_count() or 1, help="workers, and CPUs of the local Ray")
    args = parser.parse_args()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    specs = jobs(args.timesteps, args.runs, args.scenarios)
    print(f"{machine()}; {args.processes} workers; load average {os.getloadavg()[0]:.1f} at the start")
    print(
        f"{args.runs} training runs of {args.timesteps:,} transitions, "
        f"then {2 * args.runs} evaluations of {args.scenarios} scenarios"
    )
    results: dict[str, list[dict[str, float]]] = {"local": [], "ray": []}
    for round_ in range(args.rounds):
        for name in results:
            results[name].append(one_round(name, args.processes, specs, args.scenarios))
            r = results[name][-1]
            print(
                f"  round {round_ + 1} {name}: start {r['start']:.1f} s, jobs {r['jobs']:.1f} s, job CPU {r['cpu']:.1f} s",
                flush=True,
            )
    print(f"load average {os.getloadavg()[0]:.1f} at the end\n")
    print("| backend | start (s) | jobs, wall (s) | jobs, CPU (s) | start + jobs (s) |")
    print("|---|---|---|---|---|")
    medians = {}
    for name, rounds in results.items():
        m = {key: median([r[key] for r in rounds]) for key in ("start", "jobs", "cpu")}
        m["total"] = median([r["start"] + r["jobs"] for r in rounds])
        medians[name] = m
        print(f"| {name} | {m['start']:.1f} | {m['jobs']:.1f} | {m['cpu']:.1f} | {m['total']:.1f} |")
    print(
        f"\nlocal / Ray wall time, medians: jobs {medians['local']['jobs'] / medians['ray']['jobs']:.2f}x, "
        f"start + jobs {medians['local']['total'] / medians['ray']['total']:.2f}x (above 1: Ray is faster)"
    )


if __name__ == "__main__":
    main()
