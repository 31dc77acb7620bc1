"""Golden trajectories: FreeFlightEnv and FreeFlightVecEnv replay, bit for bit, what the code before the core refactor played.

The fixture was written by ``python -m tests.freeflight_golden --write`` at commit 93accd0, before the
refactor, and must never be rewritten to make this test pass. Every stream must match exactly:
observations, rewards, dones, each info key and its type, terminal observations, the scenario queue,
and the state the renderer reads. The committed checkpoints' evaluations and any training run
started on the old code therefore see the same environment.
"""

import json
import math

import pytest

from tests.freeflight_golden import CASES, FIXTURE, run_single, run_vec

GOLDEN = json.loads(FIXTURE.read_text())
IDS = [case[0] for case in CASES]


def _differences(expected: dict, got: dict) -> list[str]:
    names = set(expected["digests"]) | set(got["digests"])
    return sorted(name for name in names if expected["digests"].get(name) != got["digests"].get(name))


@pytest.mark.parametrize("name, kwargs, settings", CASES, ids=IDS)
def test_vec_env_replays_the_golden_trajectories(name, kwargs, settings):
    expected, got = GOLDEN[name]["vec"], run_vec(kwargs, settings)
    assert got["summary"] == expected["summary"]
    assert _differences(expected, got) == []


@pytest.mark.parametrize("name, kwargs, settings", CASES, ids=IDS)
def test_single_env_replays_the_golden_trajectories(name, kwargs, settings):
    expected, got = GOLDEN[name]["single"], run_single(kwargs, settings)
    assert got["summary"] == expected["summary"]
    assert _differences(expected, got) == []


def test_the_golden_runs_cover_every_ending():
    """The fixture is only as good as what it plays: successes, collisions and truncations in both envs."""
    for kind, episodes in (("single", "episodes"), ("vec", "dones")):
        totals = {key: sum(GOLDEN[name][kind]["summary"][key] for name in IDS) for key in ("successes", "collisions")}
        assert totals["successes"] >= 40 and totals["collisions"] >= 10, (kind, totals)
        assert sum(GOLDEN[name][kind]["summary"]["truncations"] for name in IDS) >= 50
        assert sum(GOLDEN[name][kind]["summary"][episodes] for name in IDS) >= 150
    assert math.isfinite(float(GOLDEN["default"]["single"]["summary"]["return"]))
