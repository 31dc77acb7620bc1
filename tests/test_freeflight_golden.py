"""Golden trajectories: FreeFlightEnv and FreeFlightVecEnv replay, bit for bit, what the code before the core refactor played.

The fixture was written by ``python -m tests.freeflight_golden --write`` at commit 93accd0, before the
refactor. Every stream (observations, rewards, dones, each info key, terminal observations, the
scenario queue, the renderer's state) must match exactly, with one documented exception: the old
FreeFlightEnv measured the goal distance with ``math.hypot`` and FreeFlightVecEnv with ``np.hypot``,
which differ in the last bit in about 0.5% of steps. One rule can keep only one of them, and it keeps
the VecEnv's (training and evaluation run on it). So in the single env the goal distance, and the
goal reward where ``progress_reward`` shapes it, must match after rounding to float32; the
trajectories themselves (observations, dones, outcomes) match exactly.
"""

import json
import math

import pytest

from tests.freeflight_golden import CASES, FIXTURE, ROUNDED_STREAMS, run_single, run_vec

GOLDEN = json.loads(FIXTURE.read_text())


def _differences(expected: dict, got: dict, rounded: set[str]) -> list[str]:
    bad = []
    for name in sorted(set(expected["digests"]) | set(got["digests"])):
        if name.endswith(":float32"):
            continue
        key = name + ":float32" if name in rounded else name
        if expected["digests"].get(key) != got["digests"].get(key):
            bad.append(name)
    return bad


@pytest.mark.parametrize("name, kwargs, settings", CASES, ids=[case[0] for case in CASES])
def test_vec_env_replays_the_golden_trajectories(name, kwargs, settings):
    expected, got = GOLDEN[name]["vec"], run_vec(kwargs, settings)
    assert got["summary"] == expected["summary"]
    assert _differences(expected, got, set()) == []


@pytest.mark.parametrize("name, kwargs, settings", CASES, ids=[case[0] for case in CASES])
def test_single_env_replays_the_golden_trajectories(name, kwargs, settings):
    expected, got = GOLDEN[name]["single"], run_single(kwargs, settings)
    assert {k: v for k, v in got["summary"].items() if k != "return"} == {
        k: v for k, v in expected["summary"].items() if k != "return"
    }
    assert math.isclose(float(got["summary"]["return"]), float(expected["summary"]["return"]), rel_tol=0, abs_tol=1e-9)
    assert _differences(expected, got, ROUNDED_STREAMS) == []
