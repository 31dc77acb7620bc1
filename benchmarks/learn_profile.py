"""Where the time of ``SafeDQN.learn`` goes, at the experiments' training settings (and DQN's beside it).

The model trains with hyperparams/safedqn.yml (``FreeFlightVecEnv(16)``, batch 128, ``train_freq`` 1,
two gradient steps per step of the 16 envs) past its warm-up, then ``learn`` runs ``--steps``
transitions under cProfile. Each part's share is the cumulative time of the functions that do it:

* env: the VecEnv's ``step`` (with VecMonitor);
* action selection: ``_sample_action`` (the epsilon-greedy draw and the safety rule's decision);
* buffer: ``_store_transition`` (adding the step, and SafeDQN's penalty scale);
* sampling: the replay buffer's ``sample``;
* backward: ``backward`` of the loss;
* optimizer: ``clip_grad_norm_`` and the optimizer's ``step``;
* forward and TD targets: what is left of the gradient steps (``train``) after those three;
* target update: ``polyak_update`` (every ``target_update_interval``);
* the rest: what is left of ``learn`` (callbacks, logging, SB3's loop).

cProfile slows Python calls down, so the shares, not the absolute times, are what it measures; the
absolute rate without the profiler is printed first.

    python benchmarks/learn_profile.py [--steps 16000] [--algo safedqn dqn] [--set n_steps=3 ...]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time
from typing import Any

import torch as th
from _timing import machine, parse_changes
from time_to_quality import build

#: part -> the (file name ends with, function name) pairs whose cumulative time is the part's; none of a
#: part's functions calls another of its own, so their times add up.
PARTS: dict[str, tuple[tuple[str, str], ...]] = {
    "env": (("vec_monitor.py", "step_wait"),),
    "action selection": (("safedqn.py", "_sample_action"), ("off_policy_algorithm.py", "_sample_action")),
    "buffer": (("safedqn.py", "_store_transition"), ("off_policy_algorithm.py", "_store_transition")),
    "sampling": (("buffers.py", "sample"),),
    "backward": (("_tensor.py", "backward"),),
    "optimizer": (("clip_grad.py", "clip_grad_norm_"), ("optimizer.py", "wrapper")),
    "target update": (("utils.py", "polyak_update"),),
}
#: The gradient step: its forward pass and TD targets are what is left of it after sampling, backward and optimizer.
TRAIN = (("safedqn.py", "train"), ("dqn.py", "train"))
INSIDE_TRAIN = ("sampling", "backward", "optimizer")


def cumulative(stats: pstats.Stats, names: tuple[tuple[str, str], ...]) -> float:
    """The summed cumulative seconds of the functions ``names``."""
    items = stats.stats.items()  # type: ignore[attr-defined]
    return sum(v[3] for (filename, _, function), v in items if any(filename.endswith(t) and function == n for t, n in names))


def part_times(stats: pstats.Stats) -> dict[str, float]:
    """Seconds of each part, the forward pass and TD targets of the gradient steps among them."""
    found = {part: cumulative(stats, names) for part, names in PARTS.items()}
    # SafeDQN.train is the one train that runs (it does not call DQN.train).
    found["forward and TD targets"] = cumulative(stats, TRAIN[:1]) or cumulative(stats, TRAIN[1:])
    found["forward and TD targets"] -= sum(found[part] for part in INSIDE_TRAIN)
    return found


def profile(algo: str, steps: int, changes: dict[str, Any]) -> None:
    # The time-to-quality benchmark's models: the experiments' settings, 16 envs, the recipe's changes.
    model = build("SafeDQN-X" if algo == "safedqn" else "DQN-X", 0, changes)
    model.learn(model.learning_starts + 2 * model.n_envs)  # past the warm-up: every step trains
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    rate = steps / (time.perf_counter() - start)
    profiler = cProfile.Profile()
    profiler.enable()
    model.learn(steps, reset_num_timesteps=False)
    profiler.disable()
    stats = pstats.Stats(profiler)
    total = max(v[3] for k, v in stats.stats.items() if k[2] == "learn")  # type: ignore[attr-defined]
    parts = part_times(stats)
    print(f"\n{algo}: {rate:,.0f} transitions/s without the profiler ({steps:,} transitions); shares of learn under cProfile:")
    print("part | s | share")
    for part, seconds in parts.items():
        print(f"{part} | {seconds:.2f} | {seconds / total:.0%}")
    rest = total - sum(parts.values())
    print(f"the rest | {rest:.2f} | {rest / total:.0%}")
    print(f"learn | {total:.2f} | 100%")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=16_000, help="transitions measured (all 16 envs together)")
    parser.add_argument("--algo", nargs="+", choices=("safedqn", "dqn"), default=["safedqn", "dqn"])
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON", help="changes to the settings")
    args = parser.parse_args()
    if args.steps <= 0 or args.steps % 16:
        parser.error(f"--steps must be a positive multiple of the 16 envs, got {args.steps}")
    changes = parse_changes(args.set)
    th.set_num_threads(1)
    print(f"learn profile ({machine()}); changes: {changes or 'none'}")
    for algo in args.algo:
        profile(algo, args.steps, changes)


if __name__ == "__main__":
    main()
