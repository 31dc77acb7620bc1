"""Robust training against plain training: learn() time per transition, measured interleaved in one process.

The issue's target: robust training costs at most 3x SafeDQN's time per transition. Models, all with
the same network ([128, 64, 32]), optimizer (Adam, fused kernel) and hyperparameters:

* ``SafeDQN``: plain;
* ``SafeDQN + SA (IBP)``: ``robust=SARegularizer(0.03)`` (the default solver);
* ``SafeDQN + SA (PGD-10)``: ``robust=SARegularizer(0.03, solver="pgd", pgd_steps=10)``;
* ``SafeDQN + SA (CROWN-IBP)``: ``robust=SARegularizer(0.03, solver="crown-ibp", beta=(1, 1))``: beta held
  at 1, so that every step pays for the CROWN pass, as the steps of SA-DQN's ramp do (beta falls from
  1 to 0 over the ramp, and at 0 the step is IBP's); ``+ SA (CROWN-IBP, a quarter)``: the same on a
  random quarter of each batch (``fraction=0.25``);
* ``SafeDQN + adversarial``: ``robust=AdversarialTraining(PGD(0.03, steps=10))``;
* ``SafeDQN + adversarial (PGD-5)``: ``robust=AdversarialTraining(PGD(0.03, steps=5))``, the
  configuration of ``experiments.studies.robustness``;
* ``DQN``, ``RobustDQN + SA (IBP)`` and ``RobustDQN + SA (CROWN-IBP)``, for plain-DQN users.

Two settings, as in ``safedqn_learn.py``: "one-env" (``FreeFlight-v0``, batch 64, ``train_freq`` 4,
one gradient step) and "experiments" (``FreeFlightVecEnv(16)``, batch 128, ``train_freq`` 1, two
gradient steps, the paper pipeline's training settings). After a warm-up past ``learning_starts``
(with the epsilon ramp over, so every chunk pays for the full budget), chunks of ``learn`` alternate
between the models, and the medians of process CPU time per transition are compared.

    python benchmarks/robust_training.py [--repeats 5] [--chunk 2000] [--setting one-env|experiments|both] [--threads 1]
                                         [--models "SafeDQN + adversarial (PGD-5)" ...]
"""

from __future__ import annotations

import argparse
import time

import freeflight
import gymnasium as gym
import torch as th
from _timing import machine, median
from stable_baselines3 import DQN

from sb3_safedqn import RobustDQN, SafeDQN
from sb3_safedqn.attacks import PGD
from sb3_safedqn.robust import AdversarialTraining, SARegularizer

NET_ARCH = [128, 64, 32]
SETTINGS = {
    "one-env": dict(batch_size=64, train_freq=4, gradient_steps=1, learning_starts=1000),
    "experiments": dict(batch_size=128, train_freq=1, gradient_steps=2, learning_starts=2000),
}
EPSILON = 0.03


def make_env(setting: str):
    return gym.make("freeflight/FreeFlight-v0") if setting == "one-env" else freeflight.FreeFlightVecEnv(16)


def build(setting: str) -> dict[str, DQN]:
    common = dict(
        buffer_size=100_000, policy_kwargs=dict(net_arch=NET_ARCH, optimizer_kwargs={"fused": True}), seed=0,
        **SETTINGS[setting],
    )  # fmt: skip
    robust = {
        "SafeDQN + SA (IBP)": SARegularizer(EPSILON, epsilon_schedule=None),
        "SafeDQN + SA (PGD-10)": SARegularizer(EPSILON, solver="pgd", pgd_steps=10, epsilon_schedule=None),
        "SafeDQN + SA (CROWN-IBP)": SARegularizer(EPSILON, solver="crown-ibp", epsilon_schedule=None, beta=(1.0, 1.0)),
        "SafeDQN + SA (CROWN-IBP, a quarter)": SARegularizer(
            EPSILON, solver="crown-ibp", epsilon_schedule=None, beta=(1.0, 1.0), fraction=0.25
        ),  # fmt: skip
        "SafeDQN + adversarial": AdversarialTraining(PGD(EPSILON, steps=10)),
        "SafeDQN + adversarial (PGD-5)": AdversarialTraining(PGD(EPSILON, steps=5)),
    }
    models: dict[str, DQN] = {"SafeDQN": SafeDQN("MlpPolicy", make_env(setting), **common)}
    for name, training in robust.items():
        models[name] = SafeDQN("MlpPolicy", make_env(setting), robust=training, **common)
    models["DQN"] = DQN("MlpPolicy", make_env(setting), **common)
    models["RobustDQN + SA (IBP)"] = RobustDQN(
        "MlpPolicy", make_env(setting), robust=SARegularizer(EPSILON, epsilon_schedule=None), **common
    )
    models["RobustDQN + SA (CROWN-IBP)"] = RobustDQN(
        "MlpPolicy", make_env(setting), robust=SARegularizer(EPSILON, solver="crown-ibp", epsilon_schedule=None,
                                                             beta=(1.0, 1.0)), **common
    )  # fmt: skip
    return models


def measure(setting: str, repeats: int, chunk: int, only: list[str] | None = None) -> dict[str, float]:
    """Median microseconds of process CPU time per transition, per model (``only``: these models, SafeDQN and DQN)."""
    models = build(setting)
    if only:
        models = {name: model for name, model in models.items() if name in (*only, "SafeDQN", "DQN")}
    for model in models.values():
        model.learn(SETTINGS[setting]["learning_starts"] + 500)  # past learning_starts: every measured chunk trains
    cpu: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(repeats):  # interleaved, so that the machine's load hits every model alike
        for name, model in models.items():
            before, start = model.num_timesteps, time.process_time()
            model.learn(chunk, reset_num_timesteps=False)
            cpu[name].append((time.process_time() - start) / (model.num_timesteps - before) * 1e6)
    return {name: median(values) for name, values in cpu.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--chunk", type=int, default=2000, help="env steps per measured learn() chunk")
    parser.add_argument("--setting", choices=[*SETTINGS, "both"], default="both")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (on a shared 2-core machine, 2 threads contend)")
    parser.add_argument("--models", nargs="+", default=None, help="only these models (SafeDQN and DQN are always measured)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    print(
        f"learn() CPU microseconds per transition, median of {args.repeats} interleaved chunks of {args.chunk} ({machine()})"
    )
    for setting in SETTINGS if args.setting == "both" else [args.setting]:
        times = measure(setting, args.repeats, args.chunk, args.models)
        print(f"  {setting}: {'model':<36} {'us/transition':>14} {'x SafeDQN':>10} {'x DQN':>7}")
        for name, value in times.items():
            print(
                f"  {'':<{len(setting) + 1}} {name:<36} {value:>14,.0f} {value / times['SafeDQN']:>10.2f} "
                f"{value / times['DQN']:>7.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
