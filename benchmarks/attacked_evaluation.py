"""Evaluation under a strategically-timed FGSM attack against clean evaluation, decisions per second.

SafeDQN-X (untrained weights: speed does not depend on them) on 10-route scenarios, batched in a
FreeFlightVecEnv. beta is set to the clean preferences' 85th percentile so that about 15% of the
decisions are attacked, as in the paper's strategically-timed runs. Gradients are computed only
for the attacked decisions. Also shown: attacking every decision.

    python benchmarks/attacked_evaluation.py [--scenarios 300] [--repeats 3]
"""

from __future__ import annotations

import argparse

import freeflight
import gymnasium as gym
import numpy as np
from _timing import interleaved_rates, machine, median
from freeflight import FreeFlightVecEnv

from sb3_safedqn import SafeDQN
from sb3_safedqn.attacks import FGSM, Always, StrategicallyTimed, VecAttack
from sb3_safedqn.evaluation import evaluate_safety


def clean_preferences(model: SafeDQN, n_envs: int, steps: int = 100) -> np.ndarray:
    """The safety head's preferences p(x) along clean rollouts (an epsilon-0 attack perturbs nothing but reports them)."""
    probe = VecAttack(FreeFlightVecEnv(n_envs, n_routes=10), model, FGSM(0.0), timing=Always(), target="safety", seed=0)
    obs, preferences = probe.reset(), []
    for _ in range(steps):
        obs, _, _, infos = probe.step(model.predict(obs, deterministic=True)[0])
        preferences.extend(info["attack"]["preference"] for info in infos)
    return np.asarray(preferences)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=300)
    parser.add_argument("--n-envs", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    model = SafeDQN("MlpPolicy", gym.make("freeflight/FreeFlight-v0"), buffer_size=10, seed=0)
    scenarios = freeflight.paired_scenarios(args.scenarios, 10, 30_000)
    beta = float(np.percentile(clean_preferences(model, args.n_envs), 85))
    envs = {
        "clean": FreeFlightVecEnv(args.n_envs),
        "ST FGSM": VecAttack(FreeFlightVecEnv(args.n_envs), model, FGSM(0.03), StrategicallyTimed(beta), target="safety"),
        "FGSM always": VecAttack(FreeFlightVecEnv(args.n_envs), model, FGSM(0.03), Always(), target="safety"),
    }
    frequencies = {}

    def run(name):
        def work() -> int:
            metrics = evaluate_safety(model, envs[name], scenarios=scenarios)
            frequencies[name] = metrics.attack_frequency
            return sum(metrics.records.decisions)

        return work

    results = interleaved_rates({name: run(name) for name in envs}, args.repeats)
    clean = median(results["clean"])
    print(f"evaluation decisions/s, {args.scenarios} scenarios, {args.n_envs} envs ({machine()}; median of {args.repeats})")
    for name in envs:
        value = median(results[name])
        frequency = "" if frequencies[name] is None else f"  attack frequency {100 * frequencies[name]:.0f}%"
        print(f"  {name:<12} {value:>9,.0f} decisions/s  {value / clean:5.2f} x clean{frequency}")


if __name__ == "__main__":
    main()
