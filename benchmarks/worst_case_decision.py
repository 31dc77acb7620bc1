"""The worst-case safety rule's cost per decision, and the bounds' costs: IBP against CROWN, measured interleaved.

Two measurements, on SafeDQN-X's network (FreeFlight's 20 observations, 9 actions, two [128, 64, 32]
trunks; the weights of ``--model``, a trained checkpoint, if given, else fresh ones of that shape:
the cost does not depend on the weights) and on FreeFlight observations:

* **per decision**: ``model.predict(obs, deterministic=True)`` with the plain safety rule, and with
  ``robust_selection`` at epsilon 0.01 by IBP, CROWN-IBP and CROWN, for one observation (acting in one env)
  and for a batch of 50 (evaluation's); the ratio to the plain decision is the issue's measure
  (target <= 3x);
* **per bound**: ``certify`` on 128 observations (float64, the certificate) by IBP and by CROWN, and
  the training bound of ``SARegularizer`` on a batch of 128 (float32, forward and backward through
  the violation bound), by IBP, CROWN-IBP and CROWN;
* **what the bounds buy** (with ``--model``, a trained network): on the model's own decisions (20
  clean episodes' first 15 steps), at epsilon 0.003, 0.01 and 0.03 (2.4, 8 and 24 px), the fraction
  certified, and with the worst-case rule the mean size of the worst-case safe set against the
  safety rule's, the share of decisions where it is empty, and the share whose action changes.

Each candidate runs ``--calls`` times per measurement, the candidates take turns for ``--repeats``
rounds, and the medians of wall time per call are printed with their ratios.

    python benchmarks/worst_case_decision.py [--repeats 7] [--calls 50] [--threads 1]
        [--model results/checkpoints/SafeDQN-X-seed0.selected.zip] [--parts decisions bounds tightness]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch as th
from _timing import machine, median
from freeflight import FreeFlightVecEnv

from sb3_safedqn import SafeDQN
from sb3_safedqn.robust import DecisionBounds, SARegularizer, WorstCaseSafety, certify, observation_box

EPSILON = 0.01  # 8 px of FreeFlight's 800 px airspace


def observations(n: int, seed: int = 0) -> np.ndarray:
    """FreeFlight observations along a few random steps of ``n`` envs (the model sees these units)."""
    env = FreeFlightVecEnv(n, n_routes=10, relative_positions=True)
    env.seed(seed)
    obs = env.reset()
    rng = np.random.default_rng(seed)
    for _ in range(20):
        obs, *_ = env.step(rng.integers(0, 9, size=n))
    return obs.astype(np.float32)


def timed(work: Callable[[], object], calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        work()
    return (time.perf_counter() - start) / calls


def interleaved(works: dict[str, Callable[[], object]], repeats: int, calls: int) -> dict[str, float]:
    seconds: dict[str, list[float]] = {name: [] for name in works}
    for work in works.values():
        work()  # warm-up: caches, first-call allocations
    for _ in range(repeats):
        for name, work in works.items():
            seconds[name].append(timed(work, calls))
    return {name: median(values) for name, values in seconds.items()}


def load(path: str | None) -> SafeDQN:
    if path:
        return SafeDQN.load(path, device="cpu")
    return SafeDQN("MlpPolicy", FreeFlightVecEnv(1, relative_positions=True), buffer_size=10, seed=0,
                   policy_kwargs={"net_arch": [128, 64, 32]}, device="cpu")  # fmt: skip


def decisions(model: SafeDQN, repeats: int, calls: int) -> None:
    rules = {"plain": None, "worst-case, IBP": WorstCaseSafety(EPSILON, "ibp"),
             "worst-case, CROWN-IBP": WorstCaseSafety(EPSILON, "crown-ibp"),
             "worst-case, CROWN": WorstCaseSafety(EPSILON, "crown")}  # fmt: skip
    for batch in (1, 50):
        obs = observations(batch)

        def decide(rule: WorstCaseSafety | None, obs: np.ndarray = obs) -> Callable[[], object]:
            def work() -> object:
                model.robust_selection = rule
                return model.predict(obs, deterministic=True)

            return work

        times = interleaved({name: decide(rule) for name, rule in rules.items()}, repeats, calls)
        print(f"  predict, batch {batch:>3}: {'rule':<20} {'us/call':>9} {'us/decision':>12} {'x plain':>8}")
        for name, seconds in times.items():
            print(f"  {'':<18} {name:<20} {seconds * 1e6:>9,.0f} {seconds * 1e6 / batch:>12,.1f} "
                  f"{seconds / times['plain']:>8.2f}", flush=True)  # fmt: skip
    model.robust_selection = None


def bounds(model: SafeDQN, repeats: int, calls: int) -> None:
    obs = observations(128, seed=1)
    certifications = {method: (lambda m=method: certify(model, obs, EPSILON, method=m)) for method in ("ibp", "crown")}
    times = interleaved(certifications, repeats, max(1, calls // 10))
    print(f"  certify, 128 observations (float64): {'method':<10} {'ms/call':>9} {'x IBP':>7}")
    for name, seconds in times.items():
        print(f"  {'':<36} {name:<10} {seconds * 1e3:>9,.2f} {seconds / times['ibp']:>7.2f}", flush=True)

    decision = DecisionBounds(model)
    batch = th.as_tensor(obs)
    low, high = model.observation_bounds()
    clean = decision.decide(batch)
    box = observation_box(batch, EPSILON, low, high)

    def training(method: str) -> Callable[[], object]:
        def work() -> object:
            model.policy.zero_grad()
            loss = SARegularizer(EPSILON)._hinge(decision.violation_bound(box, clean, method=method))
            loss.backward()
            return loss

        return work

    times = interleaved({m: training(m) for m in ("ibp", "crown-ibp", "crown")}, repeats, max(1, calls // 5))
    print(f"  training bound, batch 128 (float32, forward + backward): {'method':<10} {'ms/call':>9} {'x IBP':>7}")
    for name, seconds in times.items():
        print(f"  {'':<56} {name:<10} {seconds * 1e3:>9,.2f} {seconds / times['ibp']:>7.2f}", flush=True)


def tightness(model: SafeDQN) -> None:
    env = FreeFlightVecEnv(20, n_routes=10, relative_positions=True)
    env.seed(5)
    obs, seen = env.reset(), []
    for _ in range(15):
        seen.append(obs)
        obs, *_ = env.step(model.predict(obs, deterministic=True)[0])
    batch = np.concatenate(seen).astype(np.float32)
    plain = model.predict(batch, deterministic=True)[0]
    print(f"  what the bounds buy, on {len(batch)} of the model's own decisions:")
    print(f"  {'epsilon':<16} {'method':<10} {'certified':>9} {'safe set':>14} {'empty':>7} {'changed':>8}")
    for epsilon in (0.003, 0.01, 0.03):
        for method in ("ibp", "crown-ibp", "crown"):
            certified = certify(model, batch, epsilon, method=method).mean()
            model.robust_selection = WorstCaseSafety(epsilon, method)
            explanation = model.explain(batch)
            safe, plain_safe = explanation.worst_case_safe.sum(axis=1).mean(), explanation.safe_actions.sum(axis=1).mean()
            empty = (~explanation.worst_case_safe.any(axis=1)).mean()
            changed = (explanation.action != plain).mean()
            sets = f"{safe:.2f} of {plain_safe:.2f}"
            print(f"  {f'{epsilon} ({epsilon * 800:g} px)':<16} {method:<10} {100 * certified:>8.1f}% {sets:>14} "
                  f"{100 * empty:>6.1f}% {100 * changed:>7.1f}%", flush=True)  # fmt: skip
    model.robust_selection = None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--calls", type=int, default=50, help="calls per measurement (certify: a tenth, training: a fifth)")
    parser.add_argument("--model", default=None, help="a saved SafeDQN-X (default: fresh weights of its shape)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--parts", nargs="+", choices=["decisions", "bounds", "tightness"],
                        default=["decisions", "bounds", "tightness"], help="tightness needs --model")  # fmt: skip
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    model = load(args.model)
    print(f"worst-case rule and bounds at epsilon {EPSILON}, medians of {args.repeats} interleaved rounds ({machine()})")
    print(f"  model: {args.model or 'fresh SafeDQN-X weights'}, threshold {model.safety_threshold!r}")
    if "decisions" in args.parts:
        decisions(model, args.repeats, args.calls)
    if "bounds" in args.parts:
        bounds(model, args.repeats, args.calls)
    if args.model and "tightness" in args.parts:
        tightness(model)


if __name__ == "__main__":
    main()
