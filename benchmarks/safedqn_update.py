"""SafeDQN's training speed against SB3's DQN, measured interleaved in one process.

Both learn FreeFlight-v0 (one env, as ``SafeDQN("MlpPolicy", env).learn()`` would) with the same
``net_arch`` [128, 64, 32], ``train_freq``, ``batch_size`` and ``learning_starts``; after a warm-up
past ``learning_starts``, chunks of ``learn`` alternate between the models. Also printed: the time
of one gradient step at batch 64, fused and unfused, against the reference implementation's
80 ms (quoted from the issue, measured on our 2-core machines, not in this run).

SafeDQN's policy uses Adam's fused kernel by default (``SafeDQNPolicy``; about 3x faster steps
on these small networks); the "DQN + fused Adam" row gives SB3's DQN the same kernel, so the ratio
against it isolates what the stacked goal and safety networks cost. The baseline is SB3's DQN as
it ships.

    python benchmarks/safedqn_update.py [--chunk 3000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import freeflight  # noqa: F401
import gymnasium as gym
from _timing import interleaved_rates, machine, median
from stable_baselines3 import DQN

from sb3_safedqn import SafeDQN

REFERENCE_GRADIENT_STEP_MS = 80.0
REFERENCE_TRAINING_STEPS_PER_SECOND = 190.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chunk", type=int, default=3000, help="env steps per measured learn() chunk")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--train-freq", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=32)
    args = parser.parse_args()
    common = dict(
        learning_starts=1000, train_freq=args.train_freq, batch_size=args.batch_size, buffer_size=100_000,
        policy_kwargs=dict(net_arch=[128, 64, 32]), seed=0,
    )  # fmt: skip
    models = {
        "DQN": DQN("MlpPolicy", gym.make("freeflight/FreeFlight-v0"), **common),
        # Not the baseline: SB3's DQN given the fused Adam kernel SafeDQN uses by default, to show
        # how much of SafeDQN's speed comes from the optimizer rather than from the fused networks.
        "DQN + fused Adam": DQN(
            "MlpPolicy",
            gym.make("freeflight/FreeFlight-v0"),
            **{**common, "policy_kwargs": {"net_arch": [128, 64, 32], "optimizer_kwargs": {"fused": True}}},
        ),
        "SafeDQN (fused)": SafeDQN("MlpPolicy", gym.make("freeflight/FreeFlight-v0"), **common),
        "SafeDQN (unfused)": SafeDQN(
            "MlpPolicy",
            gym.make("freeflight/FreeFlight-v0"),
            **{**common, "policy_kwargs": {"net_arch": [128, 64, 32], "fused": False}},
        ),
    }
    for model in models.values():
        model.learn(2000)  # past learning_starts: every chunk below trains

    def chunk(model):
        def work() -> int:
            model.learn(args.chunk, reset_num_timesteps=False)
            return args.chunk

        return work

    results = interleaved_rates({name: chunk(model) for name, model in models.items()}, args.repeats)
    dqn = median(results["DQN"])
    print(f"learn() env steps/s on FreeFlight-v0 ({machine()}; train_freq={args.train_freq}, batch {args.batch_size}, "
          f"median of {args.repeats} chunks of {args.chunk})")  # fmt: skip
    for name in models:
        value = median(results[name])
        print(f"  {name:<18} {value:>8,.0f} steps/s   {value / dqn:5.2f} x DQN   "
              f"{value / REFERENCE_TRAINING_STEPS_PER_SECOND:6.1f} x reference (190/s, quoted)")  # fmt: skip

    print("one gradient step at batch 64 (median of 200):")
    for name, model in models.items():
        timings = []
        for _ in range(200):
            start = time.perf_counter()
            model.train(gradient_steps=1, batch_size=64)
            timings.append(time.perf_counter() - start)
        step_ms = 1000 * median(timings)
        print(
            f"  {name:<18} {step_ms:6.2f} ms   reference 80 ms (quoted): {REFERENCE_GRADIENT_STEP_MS / step_ms:5.0f} x faster"
        )


if __name__ == "__main__":
    main()
