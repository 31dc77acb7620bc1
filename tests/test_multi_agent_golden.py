"""Golden trajectories: FreeFlightMultiAgentVecEnv and the PettingZoo env replay, bit for bit, what the code
played before the multi-agent core was made faster at 50 aircraft.

The fixture was written by ``python -m tests.multi_agent_golden --write`` at commit 8e6ec72 and must never
be rewritten to make this test pass: every stream (observations, rewards, dones, each info key and its
type, which rows were alive, the queue's tags, the conflict-cluster summaries, the final positions)
must match exactly, so that a model trained or evaluated before sees the same environment.
"""

import json

import pytest

from tests.multi_agent_golden import CASES, FIXTURE, run_parallel, run_vec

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
def test_parallel_env_replays_the_golden_trajectories(name, kwargs, settings):
    expected, got = GOLDEN[name]["parallel"], run_parallel(kwargs, settings)
    assert got["summary"] == expected["summary"]
    assert _differences(expected, got) == []


def test_the_golden_runs_cover_every_ending():
    """The fixture is only as good as what it plays: successes, NMACs, truncations, scenarios played out."""
    keys = ("successes", "collisions", "truncations", "scenarios")
    totals = {key: sum(GOLDEN[name]["vec"]["summary"][key] for name in IDS) for key in keys}
    assert totals["successes"] >= 100 and totals["collisions"] >= 100 and totals["truncations"] >= 100, totals
    assert totals["scenarios"] >= 10 and sum(GOLDEN[name]["parallel"]["summary"]["scenarios"] for name in IDS) >= 10
