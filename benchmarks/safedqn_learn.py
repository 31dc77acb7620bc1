"""SafeDQN.learn against SB3's DQN.learn: env steps per second, measured interleaved in one process.

Two settings, each with the same network, optimizer and hyperparameters for both algorithms:

* "one env": ``gym.make("freeflight/FreeFlight-v0")``, ``net_arch`` [128, 64, 32], batch 64,
  ``train_freq`` 4, one gradient step (the issue's target: SafeDQN at least 0.9x DQN);
* "experiments": ``FreeFlightVecEnv(16)``, batch 128, ``train_freq`` 1, two gradient steps (the
  paper pipeline's training settings).

SafeDQN's policy uses Adam's fused kernel by default, so DQN gets ``optimizer_kwargs={"fused": True}``
too: the ratio then measures what the two heads and the safety rule cost, not the optimizer.
After a warm-up past ``learning_starts``, chunks of ``learn`` alternate between the two models and the
medians are compared.

    python benchmarks/safedqn_learn.py [--repeats 7] [--chunk 4000] [--setting one-env|experiments|both] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import freeflight
import gymnasium as gym
import torch as th
from _timing import machine, median
from stable_baselines3 import DQN

from sb3_safedqn import SafeDQN

NET_ARCH = [128, 64, 32]
SETTINGS = {
    "one-env": dict(batch_size=64, train_freq=4, gradient_steps=1, learning_starts=1000),
    "experiments": dict(batch_size=128, train_freq=1, gradient_steps=2, learning_starts=5000),
}


def make_env(setting: str):
    if setting == "one-env":
        return gym.make("freeflight/FreeFlight-v0")
    return freeflight.FreeFlightVecEnv(16)


def build(setting: str) -> dict[str, DQN]:
    common = dict(
        buffer_size=100_000, policy_kwargs=dict(net_arch=NET_ARCH, optimizer_kwargs={"fused": True}), seed=0,
        **SETTINGS[setting],
    )  # fmt: skip
    return {"DQN": DQN("MlpPolicy", make_env(setting), **common), "SafeDQN": SafeDQN("MlpPolicy", make_env(setting), **common)}


def measure(setting: str, repeats: int, chunk: int) -> dict[str, dict[str, float]]:
    """Median env steps per second of wall-clock time and of this process's CPU time, per model."""
    models = build(setting)
    warm_up = SETTINGS[setting]["learning_starts"] + 1000
    for model in models.values():
        model.learn(warm_up)  # past learning_starts: every measured chunk trains
    wall: dict[str, list[float]] = {name: [] for name in models}
    cpu: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(repeats):  # interleaved, so that the machine's load hits both alike
        for name, model in models.items():
            before, start, start_cpu = model.num_timesteps, time.perf_counter(), time.process_time()
            model.learn(chunk, reset_num_timesteps=False)
            steps = model.num_timesteps - before
            wall[name].append(steps / (time.perf_counter() - start))
            cpu[name].append(steps / (time.process_time() - start_cpu))
    # The training step alone (what the two networks and the joint bootstrap cost), in CPU time.
    config = SETTINGS[setting]
    train: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(repeats):
        for name, model in models.items():
            start_cpu = time.process_time()
            for _ in range(20):
                model.train(gradient_steps=config["gradient_steps"], batch_size=config["batch_size"])
            train[name].append((time.process_time() - start_cpu) / 20 * 1e6)
    return {
        name: {"wall": median(wall[name]), "cpu": median(cpu[name]), "train_us": median(train[name])} for name in models
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--chunk", type=int, default=4000, help="env steps per measured learn() chunk")
    parser.add_argument("--setting", choices=[*SETTINGS, "both"], default="both")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (on a shared 2-core machine, 2 threads contend)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    print(f"learn() env steps/s, median of {args.repeats} interleaved chunks of {args.chunk} ({machine()})")
    print("  'cpu' counts this process's CPU time only, which a busy shared machine disturbs far less than wall-clock time")
    print(f"  {'setting':<12} {'':>5} {'DQN':>9} {'SafeDQN':>9} {'ratio':>6}")
    for setting in SETTINGS if args.setting == "both" else [args.setting]:
        rates = measure(setting, args.repeats, args.chunk)
        for clock in ("wall", "cpu"):
            dqn, safe = rates["DQN"][clock], rates["SafeDQN"][clock]
            print(f"  {setting:<12} {clock:>5} {dqn:>9,.0f} {safe:>9,.0f} {safe / dqn:>6.2f}", flush=True)
        dqn, safe = rates["DQN"]["train_us"], rates["SafeDQN"]["train_us"]
        print(f"  {setting:<12} train() CPU us per call: DQN {dqn:,.0f}, SafeDQN {safe:,.0f} ({safe / dqn:.2f}x)", flush=True)


if __name__ == "__main__":
    main()
