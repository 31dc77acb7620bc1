"""The multi-agent study (issue 14): shared SafeDQN-X and DQN-X flying every aircraft of a
multi-agent FreeFlight airspace, against a heuristic pilot and a no-resolution baseline, on paired
scenarios with 5, 10 and 20 aircraft, clean and with one compromised aircraft per scenario.

    python -m experiments.multi_agent                          # train (resumable), evaluate, write the results
    python -m experiments.multi_agent --stages train           # only train
    python -m experiments.multi_agent --timesteps 400000       # a smaller budget (say so in the results)
    python -m experiments.multi_agent --figures-only           # redraw the figure from the saved models

Resumable: a finished run or evaluation is skipped, an interrupted run continues from its last
checkpoint. Training runs on the experiments' backend (``--backend local``: one job per core).
Outputs: ``results/multi_agent.json``, ``results/multi_agent.md`` and
``results/figures/multi_agent_scenario.png``; runs, checkpoints and the evaluation cache in
``--results`` (``results/multi_agent``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Sequence
from typing import Any

from experiments.runner import BACKENDS, make_backend
from experiments.specs import ScenarioSet, TrainSpec, training_spec

#: Controlled aircraft per airspace in training, and the scaling evaluation's counts.
TRAIN_AIRCRAFT = 10
SCALING_AIRCRAFT = (5, 10, 20)
#: The multi-agent env of training and evaluation: no route traffic (the other aircraft are the
#: traffic), the k = 3 nearest of them; the rest is hyperparams/safedqn.yml's env_kwargs.
MULTI_AGENT_ENV = {"n_aircraft": TRAIN_AIRCRAFT, "n_routes": 0, "observation": "knn", "k_neighbors": 3}
#: Airspaces stepped together in training: 4 x 10 aircraft = 40 rows, with 5 gradient steps per
#: step, keeps the YAML's 2 gradient steps per 16 transitions (one update per 8 transitions).
TRAIN_AIRSPACES = 4
GRADIENT_STEPS = 5
VEC_ENV = "experiments.multi_agent:aircraft_rows"
#: The paper's rule: the mean threshold, whatever the library's default.
PAPER_RULE = {"safety_threshold": "mean"}
MODELS = {"SafeDQN-X": ("SafeDQN", PAPER_RULE), "DQN-X": ("DQN", {})}
#: Airspace scenario seeds (flight seeds are airspace seed * n_aircraft + aircraft): validation, test.
VALIDATION_AIRSPACES = (20, 30_000)
TEST_AIRSPACES = 1000
TEST_BASE_SEED = 100_000
SEEDS = (0, 1)


def aircraft_rows(n_envs: int, n_aircraft: int = TRAIN_AIRCRAFT, **env_kwargs: Any) -> Any:
    """A :class:`~freeflight.FreeFlightMultiAgentVecEnv` with ``n_envs`` rows (``n_envs / n_aircraft``
    airspaces): the ``cls(n_envs, **env_kwargs)`` the experiments' jobs build, counted in rows as SB3
    counts transitions."""
    from freeflight import FreeFlightMultiAgentVecEnv

    if n_envs % n_aircraft:
        raise ValueError(f"n_envs ({n_envs}) must be a multiple of n_aircraft ({n_aircraft}): one row per aircraft")
    return FreeFlightMultiAgentVecEnv(n_envs // n_aircraft, n_aircraft, **env_kwargs)


def flights(n_airspaces: int, base_airspace_seed: int, n_aircraft: int) -> ScenarioSet:
    """Every flight of ``n_airspaces`` airspace scenarios as a :class:`ScenarioSet` (the env's own route count)."""
    return ScenarioSet(n_airspaces * n_aircraft, None, base_airspace_seed * n_aircraft)


def run_name(model: str, seed: int) -> str:
    return f"MA-{model}-seed{seed}"


def training_specs(timesteps: int, seeds: Sequence[int] = SEEDS, models: Sequence[str] = tuple(MODELS)) -> list[TrainSpec]:
    """Every model on every seed, with the YAML's settings and the multi-agent env."""
    rows = TRAIN_AIRSPACES * TRAIN_AIRCRAFT
    eval_every = 100_000 if timesteps % 100_000 == 0 else timesteps // 4
    specs = []
    for seed in seeds:
        for model in models:
            algorithm, hyperparameters = MODELS[model]
            spec = training_spec(
                run_name(model, seed), algorithm, timesteps, seed,
                validation=flights(*VALIDATION_AIRSPACES, TRAIN_AIRCRAFT), eval_every=eval_every,
                env_kwargs=MULTI_AGENT_ENV, hyperparameters={**hyperparameters, "gradient_steps": GRADIENT_STEPS},
                tags={"model": model, "aircraft": TRAIN_AIRCRAFT},
            )  # fmt: skip
            specs.append(dataclasses.replace(spec, n_envs=rows, vec_env=VEC_ENV, validation_n_envs=100))
    return specs


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.multi_agent", description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=None, help="training transitions per model (the YAML's by default)")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument("--stages", nargs="+", default=["train", "evaluate"], choices=["train", "evaluate"])
    parser.add_argument("--backend", default="local", choices=sorted(BACKENDS))
    parser.add_argument("--processes", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--results", default=os.path.join("results", "multi_agent"))
    args = parser.parse_args(argv)
    from experiments.settings import load_settings

    timesteps = args.timesteps or load_settings("safedqn").n_timesteps
    specs = training_specs(timesteps, args.seeds, args.models)
    if "train" in args.stages:
        with make_backend(args.backend, processes=args.processes) as backend:
            backend.run(specs, args.results, "training")


if __name__ == "__main__":
    main()
