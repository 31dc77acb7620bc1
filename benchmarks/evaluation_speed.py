"""evaluate_safety on 1000 paired scenarios: batched FreeFlightVecEnv with batched inference, against one env.

The model is an untrained SafeDQN-X (its episodes run long, the slow case). The paths play the
same scenarios and must produce the same records. The single-env path runs every 10th scenario,
and the rounds path (a DummyVecEnv of FreeFlightEnvs, which has no scenario queue and is seeded
through VecEnv.seed in windows of consecutive seeds) a block of 100 consecutive ones; their times
are scaled to the whole set, all measured in this run.

    python benchmarks/evaluation_speed.py [--scenarios 1000] [--n-envs 100]
"""

from __future__ import annotations

import argparse
import time

import freeflight
import gymnasium as gym
from _timing import machine
from freeflight import FreeFlightEnv, FreeFlightVecEnv
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_safedqn import SafeDQN
from sb3_safedqn.evaluation import evaluate_safety


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=1000)
    parser.add_argument("--n-envs", type=int, default=100)
    args = parser.parse_args()
    model = SafeDQN("MlpPolicy", gym.make("freeflight/FreeFlight-v0"), buffer_size=10, seed=0)
    half = args.scenarios // 2
    scenarios = freeflight.paired_scenarios(half, 5, 10_000) + freeflight.paired_scenarios(args.scenarios - half, 10, 20_000)

    start = time.perf_counter()
    batched = evaluate_safety(model, FreeFlightVecEnv(args.n_envs), scenarios=scenarios)
    batched_seconds = time.perf_counter() - start

    sample = scenarios[::10]
    start = time.perf_counter()
    single = evaluate_safety(model, gym.make("freeflight/FreeFlight-v0"), scenarios=sample)
    single_seconds = (time.perf_counter() - start) * len(scenarios) / len(sample)
    assert single.records.env_steps == batched.records.env_steps[::10], "the two paths disagree"

    block = slice(half - 50, half + 50)  # 50 five-route and 50 ten-route scenarios
    start = time.perf_counter()
    rounds = evaluate_safety(model, DummyVecEnv([FreeFlightEnv] * 10), scenarios=scenarios[block])
    rounds_seconds = (time.perf_counter() - start) * len(scenarios) / len(scenarios[block])
    assert rounds.records.env_steps == batched.records.env_steps[block], "the rounds path disagrees"

    decisions = sum(batched.records.decisions)
    print(f"evaluate_safety, {args.scenarios} paired scenarios ({machine()})")
    print(f"  batched, {args.n_envs} envs: {batched_seconds:6.2f} s  ({decisions / batched_seconds:,.0f} decisions/s)")
    print(f"  one env (scaled from {len(sample)}): {single_seconds:6.2f} s")
    print(f"  rounds, DummyVecEnv of 10 (scaled from {len(scenarios[block])}): {rounds_seconds:6.2f} s")
    print(f"  ratio: {single_seconds / batched_seconds:.1f}x faster batched")


if __name__ == "__main__":
    main()
