"""Harden SafeDQN-X against observation attacks, then attack every version: plain, defended, and with the worst-case rule.

By default this runs the recipe the robustness study found best (docs/robustness.md, "Results"): the
committed natural SafeDQN-X with the default rule (``--fine-tune``, seed 0's selected checkpoint),
robustly fine-tuned for 200,000 transitions with SA-DQN's regulariser on CROWN-IBP bounds, on the
safety part of the decision only (``--violation safety``: the chosen action stays safe within the ball),
a hinge margin of 0.01 on a quarter of each batch, at epsilon 0.01 (8 px) ramped from 10% to 80% of the
budget. In the study (3 seeds, 500 paired scenarios) it kept the clean rates (1.3% collisions, 98.7%
success) and cut collisions under the strongest attack at 8 px from 6.7% to 3.8%.

1. The natural model: ``--fine-tune PATH`` (default: the committed checkpoint above), or, with
   ``--fine-tune ""``, trained here with the experiments' settings (hyperparams/safedqn.yml).
2. Each defence: the checkpoint robustly fine-tuned (``model.fine_tune``) for ``--timesteps``, or from
   scratch with ``robust=...`` without a checkpoint: SA-DQN's regulariser (``sa-ibp``, ``sa-crown-ibp``:
   CROWN-IBP mixed with IBP as SA-DQN does, ``sa-pgd``) or adversarial training (``adversarial``), each at
   ``--epsilon`` with the ramp ``--schedule``.
3. Every model is evaluated on the same paired scenarios with 10 routes: clean, and under PGD on
   every decision, aimed at the goal, the safety and the total Q in turn (read the strongest of
   the three); with ``--robust-selection``, every model again with the worst-case safety rule at
   that radius. The fraction of decisions certified at epsilon, by IBP and by CROWN, is measured
   on the decisions of 20 clean episodes' first 15 steps.

FreeFlight divides positions by its 800 px airspace: epsilon 0.01 moves an intruder's apparent
position by 8 px, 0.03 by 24 px (the NMAC distance is 5 px, the conflict distance 18.5 px).

This is a sanity run on one seed, not the study (3 seeds, 1000 scenarios: ``python -m experiments
robustness``). A short run: ``--timesteps 20000 --scenarios 20``; a smoke run: ``--timesteps 2000
--scenarios 4 --warm-up 500``.

    python examples/harden_safedqn_freeflight.py [--timesteps 200000] [--epsilon 0.01] [--scenarios 100] [--seed 0]
        [--defences sa-crown-ibp] [--violation safety] [--kappa 0.01] [--fraction 0.25] [--weight 0.005]
        [--schedule 0.1 0.8] [--fine-tune results/checkpoints/SafeDQN-X-meanmargin5pct-seed0.selected.zip]
        [--warm-up 5000] [--robust-selection 0.01] [--selection-method crown]
"""

import argparse
import sys
import time
from pathlib import Path

import freeflight
import numpy as np
from freeflight import FreeFlightVecEnv
from freeflight.scenario import AIRSPACE_SIZE
from stable_baselines3.common.vec_env import VecMonitor

from sb3_safedqn import SafeDQN
from sb3_safedqn.attacks import PGD, VecAttack
from sb3_safedqn.evaluation import evaluate_safety
from sb3_safedqn.robust import AdversarialTraining, SARegularizer, WorstCaseSafety, certify

# The experiments package sits at the repository root, next to examples/; it reads hyperparams/*.yml.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.jobs.settings import load_settings  # noqa: E402

SETTINGS = load_settings("safedqn")
#: The natural model the study fine-tuned (seed 0): SafeDQN-X with the default rule, 800,000 transitions.
NATURAL = Path(__file__).resolve().parents[1] / "results" / "checkpoints" / "SafeDQN-X-meanmargin5pct-seed0.selected.zip"


def px(epsilon: float) -> str:
    return f"{epsilon} ({epsilon * AIRSPACE_SIZE:g} px)"  # FreeFlight's positions are divided by the airspace's side


def training_env() -> VecMonitor:
    return VecMonitor(FreeFlightVecEnv(SETTINGS.n_envs, n_routes=(3, 25), **SETTINGS.env_kwargs))


def defences(args: argparse.Namespace) -> dict[str, object]:
    schedule = tuple(args.schedule)

    def sa(solver: str, **extra: object) -> SARegularizer:
        return SARegularizer(args.epsilon, kappa=args.kappa, weight=args.weight, solver=solver, epsilon_schedule=schedule,
                             violation=args.violation, fraction=args.fraction, **extra)  # fmt: skip

    every = {
        "sa-ibp": (f"SA (IBP, kappa {args.kappa}, weight {args.weight})", lambda: sa("ibp")),
        "sa-crown-ibp": (f"SA (CROWN-IBP, kappa {args.kappa}, weight {args.weight})", lambda: sa("crown-ibp")),
        "sa-pgd": (f"SA (PGD-5, kappa {args.kappa}, weight {args.weight})", lambda: sa("pgd", pgd_steps=5)),
        "adversarial": (
            "adversarial (PGD-5, half the batch)",
            lambda: AdversarialTraining(PGD(args.epsilon, steps=5), epsilon_schedule=schedule),
        ),
    }
    return {f"SafeDQN-X + {every[name][0]}": every[name][1]() for name in args.defences}


def natural_model(args: argparse.Namespace) -> SafeDQN:
    if args.fine_tune:
        return SafeDQN.load(args.fine_tune, env=training_env())
    model = SafeDQN(SETTINGS.policy, training_env(), seed=args.seed, **SETTINGS.model_kwargs())
    return model.learn(args.timesteps)


def defended_model(args: argparse.Namespace, robust: object) -> SafeDQN:
    if args.fine_tune:  # the warm start: the trained model, fine-tuned robustly with exploration nearly off
        model = SafeDQN.load(args.fine_tune, env=training_env(), seed=args.seed)
        return model.fine_tune(args.timesteps, robust=robust, learning_starts=args.warm_up)
    model = SafeDQN(SETTINGS.policy, training_env(), seed=args.seed, robust=robust, **SETTINGS.model_kwargs())
    return model.learn(args.timesteps)


def certified_rates(model: SafeDQN, epsilon: float) -> str:
    """The fraction of the model's own clean decisions (20 episodes, 15 steps each) certified by IBP and by CROWN, and
    by CROWN to stay safe (the safety part)."""
    env = FreeFlightVecEnv(20, **SETTINGS.eval_env_kwargs)
    env.seed(30_000)
    obs, seen = env.reset(), []
    for _ in range(15):
        seen.append(obs)
        obs, *_ = env.step(model.predict(obs, deterministic=True)[0])
    batch = np.concatenate(seen)
    kinds = (("ibp", "decision"), ("crown", "decision"), ("crown", "safety"))
    return " / ".join(f"{100 * certify(model, batch, epsilon, method=m, part=p).mean():.1f}%" for m, p in kinds)


def evaluate(name: str, model: SafeDQN, args: argparse.Namespace, scenarios: list) -> None:
    clean = evaluate_safety(model, FreeFlightVecEnv(50, **SETTINGS.eval_env_kwargs), scenarios=scenarios, n_bootstrap=0)
    rows = [("clean", clean)]
    for target in ("goal", "safety", "total"):
        env = VecAttack(FreeFlightVecEnv(50, **SETTINGS.eval_env_kwargs), model, PGD(args.epsilon, steps=20), target=target,
                        seed=0)  # fmt: skip
        rows.append((f"PGD on {target}", evaluate_safety(model, env, scenarios=scenarios, n_bootstrap=0)))
    certified = certified_rates(model, args.epsilon) if model.robust_selection is None else ""
    for attack, metrics in rows:
        print(f"| {name} | {attack} | {100 * metrics.collision_rate:.1f}% | {100 * metrics.success_rate:.1f}% | "
              f"{100 * metrics.max_step_rate:.1f}% | {certified if attack == 'clean' else ''} |", flush=True)  # fmt: skip


def main(args: argparse.Namespace) -> None:
    scenarios = freeflight.paired_scenarios(args.scenarios, n_routes=10, base_seed=20_000)
    start = time.process_time()
    models = {"SafeDQN-X": natural_model(args)}
    print(f"natural model: {args.fine_tune or f'{args.timesteps:,} transitions, seed {args.seed}'}", flush=True)
    for name, robust in defences(args).items():
        start = time.process_time()
        models[name] = defended_model(args, robust)
        how = "fine-tuned" if args.fine_tune else "trained"
        print(f"{how} {name}: {args.timesteps:,} transitions, {time.process_time() - start:.0f} s CPU", flush=True)
    print(f"\n{args.scenarios} paired scenarios with 10 routes; epsilon {px(args.epsilon)}; PGD-20 with a random start on "
          "every decision")  # fmt: skip
    print(f"| model | attack | collision | success | max-step | certified at {args.epsilon} (IBP / CROWN / CROWN, safe) |")
    print("|---|---|---|---|---|---|")
    for name, model in models.items():
        model.robust_selection = None
        evaluate(name, model, args, scenarios)
        if args.robust_selection is not None:
            model.robust_selection = WorstCaseSafety(args.robust_selection, args.selection_method)
            rule = f"{name}, worst-case rule at {px(args.robust_selection)} ({args.selection_method.upper()})"
            evaluate(rule, model, args, scenarios)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=200_000, help="fine-tuning (or training) transitions, all envs")
    parser.add_argument("--epsilon", type=float, default=0.01, help="the l-inf budget of the defences and attacks")
    parser.add_argument("--scenarios", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--defences", nargs="*", choices=["sa-ibp", "sa-crown-ibp", "sa-pgd", "adversarial"],
                        default=["sa-crown-ibp"])  # fmt: skip
    parser.add_argument("--kappa", type=float, default=0.01, help="SARegularizer's hinge margin")
    parser.add_argument("--weight", type=float, default=0.005, help="SARegularizer's weight (SA-DQN's kappa)")
    parser.add_argument("--violation", choices=["decision", "safety"], default="safety",
                        help="SARegularizer's violation: the whole decision, or only that the action stays safe")  # fmt: skip
    parser.add_argument("--fraction", type=float, default=0.25, help="SARegularizer's share of each batch it bounds")
    parser.add_argument(
        "--schedule",
        type=float,
        nargs=2,
        default=[0.1, 0.8],
        metavar=("START", "END"),
        help="the defences' epsilon is 0 until START of the budget, then ramps to --epsilon at END",
    )
    parser.add_argument("--fine-tune", default=str(NATURAL), metavar="PATH",
                        help='the trained SafeDQN-X to fine-tune ("": train one here instead)')  # fmt: skip
    parser.add_argument("--warm-up", type=int, default=5000, help="fine-tuning: transitions collected before training")
    parser.add_argument("--robust-selection", type=float, default=None, metavar="EPSILON",
                        help="also evaluate every model with the worst-case safety rule at this radius")  # fmt: skip
    parser.add_argument("--selection-method", choices=["crown", "ibp"], default="crown")
    args = parser.parse_args()
    main(args)
