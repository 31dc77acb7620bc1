"""Cross-seed statistics (rliable): per-seed values, IQMs with stratified bootstrap intervals, probability of
improvement; and the exact permutation test that decides significance."""

import sys

import numpy as np
import pytest

from sb3_safedqn.evaluation import cross_seed_statistics, evaluate_safety, interquartile_mean, permutation_test

rliable = pytest.importorskip("rliable")
from rliable import metrics as rl_metrics  # noqa: E402

# Per-seed evaluations as results/table1.json keeps them ("per_seed"): SafetyMetrics.as_dict() entries.
SAFE = [{"collision_rate": c, "success_rate": s} for c, s in [(0.010, 0.97), (0.014, 0.95), (0.012, 0.96), (0.008, 0.98)]]
BASE = [{"collision_rate": c, "success_rate": s} for c, s in [(0.030, 0.94), (0.026, 0.96), (0.034, 0.93)]]


def test_iqm_and_probability_of_improvement():
    stats = cross_seed_statistics(
        {"SafeDQN-X": SAFE, "DQN-X": BASE}, ["collision_rate", "success_rate"], comparisons=[("SafeDQN-X", "DQN-X")], reps=300
    )
    np.testing.assert_array_equal(stats.per_seed["DQN-X"]["collision_rate"], [[0.030], [0.026], [0.034]])
    safe_collisions = np.array([0.010, 0.014, 0.012, 0.008])
    iqm = stats.iqm["SafeDQN-X"]["collision_rate"]
    assert iqm.value == pytest.approx(rl_metrics.aggregate_iqm(safe_collisions[:, None])) == pytest.approx(0.011)
    assert safe_collisions.min() <= iqm.low <= iqm.value <= iqm.high <= safe_collisions.max()
    # Every SafeDQN-X seed has fewer collisions than every DQN-X seed: P(improvement) = 1, lower being better.
    collisions = stats.improvement("SafeDQN-X", "DQN-X", "collision_rate")
    assert collisions.probability.value == 1.0 and not collisions.higher_is_better
    # The bootstrap interval excludes 0.5, but 4 seeds against 3 separate completely in 1 of C(7, 4) = 35
    # splits: one-sided p = 1/35, two-sided 2/35 > 0.05, so no difference can be significant here.
    assert collisions.probability.low > 0.5
    assert collisions.test.p_better == pytest.approx(1 / 35) and collisions.test.exact and collisions.test.splits == 35
    assert not collisions.testable and not collisions.significant and collisions.verdict == "not testable at 5%"
    # Success (higher is better): pairs 0.97>0.94, 0.97>0.96, ... P = (#greater + #ties/2) / 12 = 10.5 / 12.
    success = stats.improvement("SafeDQN-X", "DQN-X", "success_rate")
    assert success.higher_is_better and success.probability.value == pytest.approx(10.5 / 12)
    assert success.probability.low <= success.probability.value <= success.probability.high
    assert "not testable at 5%" in str(collisions) and "permutation p = 0.0571" in str(collisions)
    reverse = cross_seed_statistics({"a": BASE, "b": SAFE}, ["collision_rate"], comparisons=[("a", "b")], reps=100)
    assert reverse.improvement("a", "b", "collision_rate").probability.value == 0.0
    assert stats.as_dict()["probability_of_improvement"][0]["probability"][0] == 1.0


def test_one_run_of_a_model_is_never_called_significant():
    # One seed against three: the bootstrap over one run has no spread, so its interval is a point that excludes 0.5.
    groups = {"one": SAFE[:1], "DQN-X": BASE}
    stats = cross_seed_statistics(groups, ["collision_rate"], comparisons=[("one", "DQN-X")], reps=100)
    single = stats.improvement("one", "DQN-X", "collision_rate")
    assert single.probability.value == 1.0 and single.runs == (1, 3)
    assert not single.testable and not single.significant
    assert "not testable at 5%" in str(single) and "1 vs 3 seeds" in str(single)
    entry = stats.as_dict()["probability_of_improvement"][0]
    assert entry["runs"] == [1, 3] and entry["p_better"] == pytest.approx(0.25) and not entry["testable"]


def test_five_seeds_against_five_can_be_significant_and_three_against_three_cannot():
    rng = np.random.default_rng(0)
    better, worse = rng.uniform(0.00, 0.01, 5), rng.uniform(0.02, 0.03, 5)
    stats = cross_seed_statistics({"a": {"collision_rate": better}, "b": {"collision_rate": worse}}, ["collision_rate"],
                                  comparisons=[("a", "b"), ("b", "a")], reps=200)  # fmt: skip
    forward, backward = stats.improvement("a", "b", "collision_rate"), stats.improvement("b", "a", "collision_rate")
    assert forward.test.p_better == pytest.approx(1 / 252) and forward.test.p_two_sided == pytest.approx(2 / 252)
    assert forward.significant and forward.verdict == "a better"
    assert backward.significant and backward.verdict == "a better" and backward.test.p_worse == pytest.approx(1 / 252)
    three = permutation_test(better[:3], worse[:3], higher_is_better=False)
    assert three.p_better == pytest.approx(0.05) and three.smallest_p == pytest.approx(0.05)
    assert not three.testable(two_sided=False) and not three.testable()
    two = permutation_test(better[:2], worse[:2], higher_is_better=False)
    assert two.p_better == pytest.approx(1 / 6)


def test_the_permutation_test_counts_every_split_by_hand():
    # Scores a = [3, 1], b = [2, 0]; mean difference 1. The 6 splits of [3, 1, 2, 0] into two pairs give
    # differences {3,1}: 1, {3,2}: 2, {3,0}: 0, {1,2}: 0, {1,0}: -2, {2,0}: -1.
    test = permutation_test([3.0, 1.0], [2.0, 0.0])
    assert test.difference == 1.0 and test.exact and test.splits == 6
    assert test.p_better == pytest.approx(2 / 6) and test.p_worse == pytest.approx(5 / 6)
    assert permutation_test([3.0, 1.0], [2.0, 0.0], higher_is_better=False).p_better == pytest.approx(5 / 6)
    tied = permutation_test([1.0, 1.0, 1.0], [1.0, 1.0, 1.0])
    assert tied.p_better == tied.p_worse == 1.0 and tied.p_two_sided == 1.0  # identical runs: nothing to see
    assert permutation_test(np.array([[3.0, 3.0], [1.0, 1.0]]), [[2.0, 2.0], [0.0, 0.0]]).p_better == pytest.approx(2 / 6)


def test_many_runs_sample_the_splits_and_stay_seeded():
    rng = np.random.default_rng(1)
    x, y = rng.normal(0.3, 1, 12), rng.normal(0, 1, 12)  # C(24, 12) = 2.7M splits
    sampled = permutation_test(x, y, max_exact_splits=5000, seed=3)
    assert not sampled.exact and sampled.splits == 5000 and sampled.smallest_p == pytest.approx(1 / 5001)
    assert sampled == permutation_test(x, y, max_exact_splits=5000, seed=3)
    exact = permutation_test(x[:6], y[:6])
    close = permutation_test(x[:6], y[:6], max_exact_splits=100, seed=0)  # 924 splits, sampled 100
    assert exact.exact and not close.exact and abs(exact.p_better - close.p_better) < 0.15
    with pytest.raises(ValueError, match="one finite score per run"):
        permutation_test([1.0, float("nan")], [0.0])
    with pytest.raises(ValueError, match="one finite score per run"):
        permutation_test([], [0.0])


def test_seeded_reproducible_and_leaves_the_global_generator_alone():
    noisy = {"a": {"score": np.random.default_rng(1).random(8)}, "b": {"score": np.random.default_rng(2).random(8)}}
    kwargs = {"comparisons": [("a", "b")], "higher_is_better": {"score": True}, "reps": 200}
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    first = cross_seed_statistics(noisy, ["score"], seed=5, **kwargs)
    assert np.array_equal(np.random.get_state()[1], before)
    again = cross_seed_statistics(noisy, ["score"], seed=5, **kwargs)
    assert first.iqm == again.iqm and first.improvements == again.improvements
    other = cross_seed_statistics(noisy, ["score"], seed=6, **kwargs)
    assert other.iqm["a"]["score"] != first.iqm["a"]["score"]  # the seed matters: resamples differ


def test_tasks_are_strata_and_safety_metrics_are_accepted():
    from tests.test_evaluation import Constant, ScriptedEnv

    runs = [evaluate_safety(Constant(), ScriptedEnv(), seeds=range(seed, seed + 4)) for seed in range(3)]
    stats = cross_seed_statistics({"m": runs, "two tasks": {"collision_rate": np.full((3, 2), 0.5)}}, ["collision_rate"])
    assert stats.per_seed["m"]["collision_rate"].shape == (3, 1)
    assert stats.iqm["two tasks"]["collision_rate"].value == 0.5


@pytest.mark.parametrize(
    "per_seed, kwargs, match",
    [
        ({"a": [{"collision_rate": None}]}, {}, "not reported"),
        ({"a": [{"collision_rate": float("nan")}]}, {}, "non-finite"),
        ({"a": {"other": [1.0]}}, {}, "has no values"),
        ({"a": SAFE}, {"comparisons": [("a", "b")]}, "pair of the models"),
        ({"a": {"speed": [1.0]}, "b": {"speed": [2.0]}}, {"comparisons": [("a", "b")], "metrics": ["speed"]}, "direction"),
        ({"a": SAFE}, {"reps": 0}, "reps"),
        ({"a": SAFE}, {"confidence": 1.0}, "confidence"),
        ({"a": SAFE}, {"metrics": "collision_rate"}, "list of metric names"),
    ],
)
def test_bad_input(per_seed, kwargs, match):
    kwargs = {"metrics": ["collision_rate"], **kwargs}
    with pytest.raises(ValueError, match=match):
        cross_seed_statistics(per_seed, **kwargs)


def test_interquartile_mean_is_rliables():
    values = [1, 2, 3, 4, 5, 6, 7, 100]
    assert (
        interquartile_mean(values) == pytest.approx(4.5) == pytest.approx(rl_metrics.aggregate_iqm(np.array(values)[:, None]))
    )
    assert interquartile_mean([2.0, 4.0]) == 3.0
    with pytest.raises(ValueError):
        interquartile_mean([])


def test_without_rliable_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rliable", None)  # import rliable now raises ImportError
    with pytest.raises(ImportError, match=r'pip install "sb3-safedqn\[stats\]"'):
        cross_seed_statistics({"a": SAFE}, ["collision_rate"])
    with pytest.raises(ImportError, match="stats"):
        interquartile_mean([1.0, 2.0])
