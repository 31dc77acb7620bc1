"""CPU-hours of each budget of ``python -m experiments paper``, from the job CPU time of short training runs.

Trains each Table 1 model (the YAML's settings, validated on 100 scenarios at half and at the end)
for ``--timesteps`` transitions on ``LocalBackend(processes=1)``, reads the jobs' CPU time
(``backend.job_cpu_seconds``), and multiplies each model's CPU seconds per transition by the
transitions every budget trains it for (``experiments.studies.common.training_specs``). The k-curve runs
count at SafeDQN-X's rate. Evaluations are not counted (a few percent; docs/scaling.md).

    python benchmarks/budget_cpu_hours.py                 # 6 models x 65,536 transitions: a few minutes on 2 cores
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parents[1] / "envs")]

from _timing import machine  # noqa: E402

from experiments.jobs.runner import LocalBackend  # noqa: E402
from experiments.jobs.specs import ScenarioSet, training_spec  # noqa: E402
from experiments.studies import common  # noqa: E402


def cpu_seconds_per_transition(model: str, timesteps: int) -> float:
    definition = common.MODELS[model]
    validation = ScenarioSet(100, definition.validation_routes, common.VALIDATION_BASE_SEED)
    spec = training_spec(
        f"{model}-seed0", definition.algorithm, timesteps, 0, validation, timesteps // 2,
        env_kwargs=definition.env_kwargs, hyperparameters=definition.hyperparameters,
    )  # fmt: skip
    folder = tempfile.mkdtemp(prefix="cpu-hours-")
    try:
        with LocalBackend(processes=1, progress=False) as backend:
            backend.run([spec], folder, model)
        return backend.job_cpu_seconds / timesteps
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=65_536, help="training transitions per model (a multiple of 32)")
    parser.add_argument("--models", default=",".join(common.MODELS), help=f"comma-separated, from {','.join(common.MODELS)}")
    args = parser.parse_args()
    models = [m for m in args.models.split(",") if m]
    print(f"{machine()}; load average {os.getloadavg()[0]:.1f} at the start")
    rates = {}
    for model in models:
        rates[model] = cpu_seconds_per_transition(model, args.timesteps)
        print(f"  {model}: {rates[model] * 1e6:.0f} CPU-s per 1M transitions", flush=True)
    print(f"load average {os.getloadavg()[0]:.1f} at the end\n")
    print("| budget | training jobs | transitions | CPU-hours |")
    print("|---|---|---|---|")
    for name, budget in common.budgets().items():
        specs = common.training_specs(budget)
        missing = sorted({s.tags["model"] for s in specs} - set(rates))
        if missing:
            print(f"| {name} | {len(specs)} | {sum(s.timesteps for s in specs) / 1e6:.2f} M | (not measured: {missing}) |")
            continue
        seconds = sum(s.timesteps * rates[s.tags["model"]] for s in specs)
        print(f"| {name} | {len(specs)} | {sum(s.timesteps for s in specs) / 1e6:.2f} M | {seconds / 3600:.2f} |")
    dqn = [rates[m] for m in rates if m.startswith("DQN")]
    safe = [rates[m] for m in rates if m.startswith("SafeDQN")]
    if dqn and safe:
        ratio = (sum(safe) / len(safe)) / (sum(dqn) / len(dqn))
        print(f"\nSafeDQN / DQN CPU time per transition, means over the measured models: {ratio:.2f}x")


if __name__ == "__main__":
    main()
