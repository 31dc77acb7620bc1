"""Harden SafeDQN-X against observation attacks: train it plainly and with SA-DQN's regulariser, then attack both.

Both models train with the experiments' settings (hyperparams/safedqn.yml) and the same seed; the
robust one adds ``robust=SARegularizer(epsilon)`` (interval bounds, the budget ramped up over the
first half of training). Each is then evaluated on the same paired scenarios with 10 routes:
clean (with the fraction of decisions certified at epsilon), and under PGD on every decision, aimed
at the goal, the safety and the total Q in turn (the strongest of the three is the one to read).

This is a short sanity run, not the issue's experiment (which trains at the default budget, with
several seeds, and evaluates 1000 scenarios): see docs/robustness.md, "Results".

    python examples/harden_safedqn_freeflight.py [--timesteps 50000] [--epsilon 0.03] [--scenarios 100] [--seed 0]
        [--defences sa-ibp sa-pgd adversarial] [--kappa 0.1] [--weight 0.005]
"""

import argparse
import sys
import time
from pathlib import Path

import freeflight
from freeflight import FreeFlightVecEnv
from stable_baselines3.common.vec_env import VecMonitor

from sb3_safedqn import SafeDQN
from sb3_safedqn.attacks import PGD, VecAttack
from sb3_safedqn.evaluation import evaluate_safety
from sb3_safedqn.robust import AdversarialTraining, SARegularizer

# The experiments package sits at the repository root, next to examples/; it reads hyperparams/*.yml.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.jobs.settings import load_settings  # noqa: E402

SETTINGS = load_settings("safedqn")


def train(robust, timesteps: int, seed: int) -> tuple[SafeDQN, float]:
    env = VecMonitor(FreeFlightVecEnv(SETTINGS.n_envs, n_routes=(3, 25), **SETTINGS.env_kwargs))
    model = SafeDQN(SETTINGS.policy, env, seed=seed, robust=robust, **SETTINGS.model_kwargs())
    start = time.process_time()
    model.learn(timesteps)
    return model, time.process_time() - start


def defences(names: list[str], epsilon: float, kappa: float, weight: float) -> dict[str, object]:
    every = {
        "sa-ibp": (f"SA (IBP, kappa {kappa}, weight {weight})", lambda: SARegularizer(epsilon, kappa=kappa, weight=weight)),
        "sa-pgd": (
            f"SA (PGD-5, kappa {kappa}, weight {weight})",
            lambda: SARegularizer(epsilon, kappa=kappa, weight=weight, solver="pgd", pgd_steps=5),
        ),
        "adversarial": ("adversarial (PGD-5, half the batch)", lambda: AdversarialTraining(PGD(epsilon, steps=5))),
    }
    return {f"SafeDQN-X + {every[name][0]}": every[name][1]() for name in names}


def main(timesteps: int, epsilon: float, n_scenarios: int, seed: int, names: list[str], kappa: float, weight: float) -> None:
    scenarios = freeflight.paired_scenarios(n_scenarios, n_routes=10, base_seed=20_000)
    models = {}
    for name, robust in {"SafeDQN-X": None, **defences(names, epsilon, kappa, weight)}.items():
        models[name], cpu = train(robust, timesteps, seed)
        print(f"trained {name}: {timesteps:,} transitions, seed {seed}, {cpu:.0f} s CPU", flush=True)
    print(f"\n{n_scenarios} paired scenarios with 10 routes; PGD: {epsilon}, 20 steps, random start, every decision")
    print(f"| model | attack | collision | success | max-step | certified at {epsilon} |")
    print("|---|---|---|---|---|---|")
    for name, model in models.items():
        clean = evaluate_safety(
            model,
            FreeFlightVecEnv(50, **SETTINGS.eval_env_kwargs),
            scenarios=scenarios,
            certify_epsilon=epsilon,
            n_bootstrap=0,
        )
        rows = [("clean", clean)]
        for target in ("goal", "safety", "total"):
            env = VecAttack(
                FreeFlightVecEnv(50, **SETTINGS.eval_env_kwargs), model, PGD(epsilon, steps=20), target=target, seed=0
            )
            rows.append((f"PGD on {target}", evaluate_safety(model, env, scenarios=scenarios, n_bootstrap=0)))
        for attack, metrics in rows:
            certified = f"{100 * metrics.certified_rate:.1f}%" if metrics.certified_rate is not None else ""
            print(
                f"| {name} | {attack} | {100 * metrics.collision_rate:.1f}% | {100 * metrics.success_rate:.1f}% | "
                f"{100 * metrics.max_step_rate:.1f}% | {certified} |",
                flush=True,
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=50_000, help="training transitions (all envs together)")
    parser.add_argument("--epsilon", type=float, default=0.03)
    parser.add_argument("--scenarios", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--defences", nargs="+", choices=["sa-ibp", "sa-pgd", "adversarial"], default=["sa-ibp"])
    parser.add_argument("--kappa", type=float, default=0.1, help="SARegularizer's hinge margin")
    parser.add_argument("--weight", type=float, default=0.005, help="SARegularizer's weight")
    args = parser.parse_args()
    main(args.timesteps, args.epsilon, args.scenarios, args.seed, args.defences, args.kappa, args.weight)
