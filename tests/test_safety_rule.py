"""The safety-threshold rule on hand-set Q-values, for every kind of threshold."""

import numpy as np
import pytest
import torch as th

from sb3_safedqn import ThresholdRule, safe_greedy

# Two observations, four actions. Row 0: the best total (action 0) is unsafe.
Q_GOAL = th.tensor([[1.5, 0.5, 0.2, 0.0], [0.0, 0.3, 0.1, 0.2]])
Q_SAFETY = th.tensor([[-1.0, -0.2, 0.0, -0.4], [-0.1, -0.1, -0.3, 0.0]])
# totals: row 0 [0.5, 0.3, 0.2, -0.4]; row 1 [-0.1, 0.2, -0.2, 0.2]


def decide(spec):
    return safe_greedy(Q_GOAL, Q_SAFETY, ThresholdRule(spec))


def test_mean_threshold():
    decision = decide("mean")
    np.testing.assert_allclose(decision.threshold, [-0.4, -0.125])
    assert decision.safe_mask.tolist() == [[False, True, True, True], [True, True, False, True]]
    # Row 0: argmax total over {1, 2, 3} is 1. Row 1: totals 0.2 at 1 and 3 tie; argmax takes the first.
    assert decision.actions.tolist() == [1, 1]
    assert decision.overridden.tolist() == [True, False]
    np.testing.assert_allclose(decision.q_total, Q_GOAL + Q_SAFETY)


def test_median_threshold_interpolates():
    decision = decide("median")
    np.testing.assert_allclose(decision.threshold, [-0.3, -0.1])
    assert decision.safe_mask.tolist() == [[False, True, True, False], [True, True, False, True]]
    assert decision.actions.tolist() == [1, 1]


def test_quantile_threshold():
    decision = decide("quantile:1.0")  # only the safest action(s) remain
    assert decision.safe_mask.tolist() == [[False, False, True, False], [False, False, False, True]]
    assert decision.actions.tolist() == [2, 3]
    low = decide("quantile:0.0")  # every action is safe: plain argmax of the total
    assert low.safe_mask.all() and low.actions.tolist() == [0, 1] and not low.overridden.any()


def test_fixed_threshold_and_empty_set_fallback():
    decision = decide(-0.15)
    assert decision.safe_mask.tolist() == [[False, False, True, False], [True, True, False, True]]
    assert decision.actions.tolist() == [2, 1]
    # Nothing reaches 0.5: the rule falls back to argmax Q_safety.
    empty = decide(0.5)
    assert not empty.safe_mask.any()
    assert empty.actions.tolist() == [2, 3]


def test_callable_threshold():
    decision = decide(lambda q: q.max(dim=-1).values - 0.25)
    np.testing.assert_allclose(decision.threshold, [-0.25, -0.25])
    assert decision.actions.tolist() == [1, 1]
    scalar = decide(lambda q: -0.15)
    assert scalar.actions.tolist() == [2, 1]
    column = decide(lambda q: q.mean(dim=-1, keepdim=True))
    assert column.actions.tolist() == decide("mean").actions.tolist()


def test_callable_threshold_bad_shape_or_value():
    with pytest.raises(ValueError, match="one value per observation"):
        decide(lambda q: q)
    with pytest.raises(ValueError, match="non-finite"):
        decide(lambda q: float("nan"))


@pytest.mark.parametrize("spec", ["average", "quantile:1.5", "quantile:x", float("inf"), True, None, [0.1]])
def test_bad_threshold_specs(spec):
    with pytest.raises(ValueError, match="safety_threshold"):
        ThresholdRule(spec)


def test_rule_matches_brute_force_on_random_values():
    generator = th.Generator().manual_seed(0)
    q_goal = th.randn(500, 9, generator=generator)
    q_safety = th.randn(500, 9, generator=generator)
    decision = safe_greedy(q_goal, q_safety, ThresholdRule("mean"))
    for i in range(500):
        safe = [a for a in range(9) if q_safety[i, a] >= q_safety[i].mean()]
        best = max(safe, key=lambda a: (q_goal[i, a] + q_safety[i, a]).item())
        assert decision.actions[i].item() == best
