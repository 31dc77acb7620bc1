"""One SafeDQN gradient step against one SB3 DQN gradient step, interleaved in one process.

Both learn FreeFlight-v0 with ``net_arch`` [128, 64, 32] and the same optimizer (Adam's fused
kernel, SafeDQN's default, given to DQN too); SafeDQN is timed with its two networks fused (the
default) and one at a time (``fused=False``, the reference path). Also printed: the reference
implementation's 80 ms per step (quoted from the issue, measured on our 2-core machines, not in
this run). ``benchmarks/safedqn_learn.py`` measures whole ``learn()`` runs.

    python benchmarks/safedqn_update.py [--batch-size 64] [--repeats 7] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import freeflight  # noqa: F401
import gymnasium as gym
import torch as th
from _timing import machine, median
from stable_baselines3 import DQN

from sb3_safedqn import SafeDQN

REFERENCE_GRADIENT_STEP_MS = 80.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=50, help="gradient steps per measured call")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (on a shared 2-core machine, 2 threads contend)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    policy_kwargs = dict(net_arch=[128, 64, 32], optimizer_kwargs={"fused": True})
    common = dict(learning_starts=1000, batch_size=args.batch_size, buffer_size=10_000, seed=0)
    models = {
        "DQN": DQN("MlpPolicy", gym.make("freeflight/FreeFlight-v0"), policy_kwargs=policy_kwargs, **common),
        "SafeDQN (fused)": SafeDQN("MlpPolicy", gym.make("freeflight/FreeFlight-v0"), policy_kwargs=policy_kwargs, **common),
        "SafeDQN (unfused)": SafeDQN(
            "MlpPolicy", gym.make("freeflight/FreeFlight-v0"), policy_kwargs={**policy_kwargs, "fused": False}, **common
        ),
    }
    for model in models.values():
        model.learn(1500)  # fills the buffer past learning_starts
    timings: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(args.repeats):  # interleaved, so that the machine's load hits every model alike
        for name, model in models.items():
            start = time.process_time()
            model.train(gradient_steps=args.steps, batch_size=args.batch_size)
            timings[name].append(1000 * (time.process_time() - start) / args.steps)
    dqn = median(timings["DQN"])
    print(f"one gradient step at batch {args.batch_size}, CPU ms, median of {args.repeats} x {args.steps} ({machine()})")
    for name in models:
        step_ms = median(timings[name])
        print(f"  {name:<18} {step_ms:6.2f} ms   {step_ms / dqn:5.2f} x DQN   "
              f"reference 80 ms (quoted): {REFERENCE_GRADIENT_STEP_MS / step_ms:5.0f} x faster")  # fmt: skip


if __name__ == "__main__":
    main()
