"""FreeFlightMultiAgentVecEnv at scale: agent env-steps per second, stepping only, one core, and where the time goes.

An "agent env-step" is one aircraft flying one simulation step: rows x decisions x ``action_repeat``.
Random actions, continuous traffic (finished aircraft respawn at once), action repeat 1 unless the case
says otherwise, after 10 steps of warm-up. Every measurement is timed by the wall clock and by the
process's CPU time (``time.process_time``: on a machine whose cores other jobs share, it counts the env's
work and not the time it waited for a core); the table gives medians of ``--repeats`` rounds. A case whose
aircraft see at most 25 others is set beside the single-agent ``FreeFlightVecEnv`` with as many rows
whose ownship checks as many others (n - 1 aircraft + r routes), in the same rounds. ``reset s`` is the
CPU time of the first ``reset()``: drawing every airspace (at 50 aircraft a start is redrawn while it is
within 37 px of another, up to 100 times).

``--baseline /path/to/checkout`` runs each round in one subprocess per checkout, alternating, so that the
load of a shared machine hits both alike, and adds the baseline's medians and the ratio. ``--profile``
splits each case's step by where its CPU time goes, the rest of the env step after: the distances between
the aircraft (and to the route intruders) and the nearest of them (``MultiAgentCore._measure``), the
conflict clusters (``_track_clusters``), the choice of the k nearest (``nearest_slots``), the rest of the
observation (``observe``), the info dicts (``infos``) and the respawns (``_after_landing``); beside the
env step, the network that acts on it: ``SafeDQN.predict`` on the same batch, with the MLP of
hyperparams/safedqn.yml (k = 3) or NeighbourAttentionExtractor (the attention observation, k = 16).

    python benchmarks/multi_agent_throughput.py [--repeats 5] [--profile] [--baseline /path/to/checkout]
        [--cases 10x102,50x20]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from _timing import machine

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
#: Agent env-steps per VecEnv measurement (at least 10 VecEnv steps).
WORK = 200_000
WARMUP = 10


@dataclass(frozen=True)
class Case:
    aircraft: int
    airspaces: int
    routes: int = 0
    repeat: int = 1
    k: int = 3
    mask: bool = False
    #: The agent env-steps/s this case should reach (the dense-airspace target; None: no target).
    target: float | None = None

    @property
    def name(self) -> str:
        extras = [f"{self.routes} routes"] * bool(self.routes) + [f"repeat {self.repeat}"] * (self.repeat != 1)
        extras += ["k 16 + mask"] * self.mask + [f"k {self.k}"] * (not self.mask and self.k != 3)
        return f"{self.aircraft}x{self.airspaces}" + "".join(f", {e}" for e in extras)

    @property
    def key(self) -> str:
        return f"{self.aircraft}x{self.airspaces}r{self.routes}a{self.repeat}k{self.k}{'m' * self.mask}"

    @property
    def rows(self) -> int:
        return self.aircraft * self.airspaces

    def env_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"n_routes": self.routes, "action_repeat": self.repeat, "k_neighbors": self.k}
        if self.mask:
            kwargs["neighbour_mask"] = True
        return kwargs


CASES = [
    Case(10, 102, target=500_000),
    Case(10, 102, k=16, mask=True),
    Case(50, 20, target=300_000),
    Case(50, 20, k=16, mask=True, target=300_000),
    Case(50, 256),
    Case(50, 256, k=16, mask=True),
    Case(20, 51),
    Case(8, 128, routes=10),
    Case(8, 128, repeat=5),
]


def steps_of(case: Case) -> int:
    return max(10, WORK // (case.rows * case.repeat))


def timed(work: Callable[[], int]) -> tuple[float, float]:
    """(wall, CPU) units per second of one run of ``work``, which returns how many units it did."""
    wall, cpu = time.perf_counter(), time.process_time()
    units = work()
    return units / (time.perf_counter() - wall), units / (time.process_time() - cpu)


def stepper(venv: Any, case: Case, seed: int = 0) -> Callable[[], int]:
    """Random actions for ``venv`` after a warm-up; returns the work of one measurement."""
    rng = np.random.default_rng(seed)
    for _ in range(WARMUP):
        venv.step(rng.integers(9, size=venv.num_envs))
    actions = rng.integers(9, size=(steps_of(case), venv.num_envs))

    def work() -> int:
        for row in actions:
            venv.step(row)
        return len(actions) * venv.num_envs * case.repeat

    return work


def build(case: Case) -> tuple[Any, Any, float]:
    """The case's multi-agent VecEnv, reset (and how long the reset took, CPU seconds), and its single-agent peer."""
    from freeflight import FreeFlightMultiAgentVecEnv, FreeFlightVecEnv

    try:
        multi = FreeFlightMultiAgentVecEnv(case.airspaces, case.aircraft, **case.env_kwargs())
    except TypeError:  # a checkout without the attention observation
        return None, None, float("nan")
    multi.seed(0)
    start = time.process_time()
    multi.reset()
    reset = time.process_time() - start
    single = None
    if case.aircraft - 1 + case.routes <= 25:
        kwargs = {**case.env_kwargs(), "n_routes": case.aircraft - 1 + case.routes}
        single = FreeFlightVecEnv(case.rows, **kwargs)
        single.seed(0)
        single.reset()
    return multi, single, reset


def measure_round(cases: list[Case]) -> dict[str, Any]:
    """One measurement of every case in this process, with whichever ``freeflight`` is on the path."""
    out: dict[str, Any] = {}
    for case in cases:
        multi, single, reset = build(case)
        if multi is None:
            out[case.key] = None
            continue
        works = {"multi": stepper(multi, case)}
        if single is not None:
            works["single"] = stepper(single, case)
        out[case.key] = {"reset": reset, **{name: timed(work) for name, work in works.items()}}
        del multi, single, works
    return out


def run_in(checkout: pathlib.Path, cases: list[Case]) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=f"{checkout}{os.pathsep}{checkout / 'envs'}", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    command = [sys.executable, __file__, "--worker", "--cases", ",".join(case.key for case in cases)]
    done = subprocess.run(command, env=env, cwd=HERE, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------- profile split
PARTS = ("distances", "clusters", "k nearest", "observation", "infos", "respawns")


def profile(case: Case) -> dict[str, float]:
    """CPU ms per VecEnv step of each part (exclusive of the parts inside it), the whole step, and the network."""
    import freeflight.multi_agent_core as mac

    multi, _, _ = build(case)
    if multi is None:
        return {}
    core = multi._core
    spent = dict.fromkeys(PARTS, 0.0)

    def timer(function: Callable[..., Any], part: str, inner: tuple[str, ...] = ()) -> Callable[..., Any]:
        def wrapped(*args: Any, **kwargs: Any) -> Any:
            before = {name: spent[name] for name in inner}
            start = time.process_time()
            result = function(*args, **kwargs)
            spent[part] += time.process_time() - start - sum(spent[name] - before[name] for name in inner)
            return result

        return wrapped

    original = mac.nearest_slots
    mac.nearest_slots = timer(original, "k nearest")
    try:
        core._track_clusters = timer(core._track_clusters, "clusters")
        core._measure = timer(core._measure, "distances", ("clusters",))
        core.observe = timer(core.observe, "observation", ("k nearest",))
        core.infos = timer(core.infos, "infos")
        multi._after_landing = timer(multi._after_landing, "respawns")
        work = stepper(multi, case, seed=1)
        for name in spent:
            spent[name] = 0.0
        start = time.process_time()
        work()
        total = time.process_time() - start
    finally:
        mac.nearest_slots = original
    steps = steps_of(case)
    split = {name: value / steps * 1e3 for name, value in spent.items()}
    split["step"] = total / steps * 1e3
    split["network"] = network_ms(case, multi)
    return split


def network_ms(case: Case, venv: Any) -> float:
    """CPU ms of ``SafeDQN.predict`` on one batch of the case's observations (median of 5)."""
    from sb3_safedqn import SafeDQN
    from sb3_safedqn.common.neighbour_attention import NeighbourAttentionExtractor

    policy_kwargs: dict[str, Any] = {"net_arch": [128, 64, 32]}
    if case.mask:
        policy_kwargs.update(features_extractor_class=NeighbourAttentionExtractor,
                             features_extractor_kwargs={"n_neighbours": case.k, "neighbour_dim": 4})  # fmt: skip
    model = SafeDQN("MlpPolicy", venv, policy_kwargs=policy_kwargs, buffer_size=1, learning_starts=0, seed=0)
    obs = venv.step(np.full(venv.num_envs, 4))[0]
    times = []
    for _ in range(5):
        start = time.process_time()
        model.predict(obs, deterministic=True)
        times.append(time.process_time() - start)
    return statistics.median(times) * 1e3


# ---------------------------------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cases", default=None, help="comma-separated case keys (default: all)")
    parser.add_argument("--baseline", type=pathlib.Path, default=None, help="another checkout, measured alternately")
    parser.add_argument("--profile", action="store_true", help="split each case's step by where its time goes")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    th.set_num_threads(1)
    known = {case.key: case for case in CASES}
    cases = CASES if args.cases is None else [known[key] if key in known else parser.error(f"unknown case {key!r}; "
                                              f"known: {sorted(known)}") for key in args.cases.split(",")]  # fmt: skip
    if args.worker:
        print(json.dumps(measure_round(cases)))
        return
    checkouts = {"this": ROOT} if args.baseline is None else {"this": ROOT, "baseline": args.baseline.resolve()}
    rounds: dict[str, list[dict[str, Any]]] = {name: [] for name in checkouts}
    for _ in range(args.repeats):
        for name, checkout in checkouts.items():
            rounds[name].append(measure_round(cases) if args.baseline is None else run_in(checkout, cases))
    print(f"FreeFlightMultiAgentVecEnv throughput, agent env-steps/s ({machine()}; median of {args.repeats} rounds, "
          f"load average {os.getloadavg()[0]:.1f})")  # fmt: skip
    columns = ["case", "rows", "reset s", "wall", "CPU", "single CPU", "multi/single"]
    columns += ["baseline CPU", "this/baseline"] * (args.baseline is not None)
    print(" | ".join(columns))
    verdicts = []
    for case in cases:
        got = [r[case.key] for r in rounds["this"] if r[case.key] is not None]
        if not got:
            print(f"{case.name} | {case.rows} | not supported by this checkout")
            continue
        wall, cpu = (statistics.median(r["multi"][clock] for r in got) for clock in (0, 1))
        row = [case.name, f"{case.rows}", f"{statistics.median(r['reset'] for r in got):.2f}", f"{wall:,.0f}", f"{cpu:,.0f}"]
        if "single" in got[0]:
            single = statistics.median(r["single"][1] for r in got)
            row += [f"{single:,.0f}", f"{cpu / single:.2f}x"]
        else:
            row += ["-", "-"]
        if args.baseline is not None:
            base = [r[case.key] for r in rounds["baseline"] if r[case.key] is not None]
            if base:
                base_cpu = statistics.median(r["multi"][1] for r in base)
                row += [f"{base_cpu:,.0f}", f"{cpu / base_cpu:.2f}x"]
            else:
                row += ["-", "-"]
        print(" | ".join(row))
        if case.target is not None:
            verdict = "met" if cpu >= case.target else f"MISSED by {1 - cpu / case.target:.0%}"
            verdicts.append(f"target {case.target:,.0f} for {case.name} ({case.rows} rows): {verdict} by the CPU clock "
                            f"({cpu:,.0f}); by the wall clock {wall:,.0f}")  # fmt: skip
    print("\n".join(verdicts))
    if args.profile:
        print("\nWhere the CPU time of one VecEnv step goes (ms, and share of the env step); network: SafeDQN.predict on "
              "the same batch (ms, and its share of env step + network)")  # fmt: skip
        print(" | ".join(["case", "env step", *PARTS, "rest of the step", "network"]))
        for case in cases:
            split = profile(case)
            if not split:
                continue
            step = split["step"]
            rest = step - sum(split[name] for name in PARTS)
            cells = [f"{split[name]:.2f} ({split[name] / step:.0%})" for name in PARTS] + [f"{rest:.2f} ({rest / step:.0%})"]
            network = split["network"]
            print(" | ".join([case.name, f"{step:.2f}", *cells, f"{network:.2f} ({network / (step + network):.0%})"]))


if __name__ == "__main__":
    main()
