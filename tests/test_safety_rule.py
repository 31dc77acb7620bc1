"""The safety-threshold rule on hand-set Q-values, for every kind of threshold."""

import numpy as np
import pytest
import torch as th
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_safedqn import ThresholdRule, safe_greedy
from sb3_safedqn.common.safety import safe_actions
from tests.profiles import examples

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


# ----------------------------------------------------------------------------- computed thresholds stay reachable
@pytest.mark.parametrize("spec", ["mean", "median", "quantile:0.5", "quantile:1.0"])
@pytest.mark.parametrize("value", [0.1, -0.3, 0.9])
def test_computed_threshold_never_exceeds_the_largest_safety_value(spec, value):
    q_safety = th.full((1, 9), value)
    assert q_safety.mean(dim=-1) > q_safety.max(dim=-1).values or spec != "mean"  # float32 rounding puts the raw mean above
    q_goal = th.arange(9.0).unsqueeze(0)
    decision = safe_greedy(q_goal, q_safety, ThresholdRule(spec))
    assert decision.threshold <= q_safety.max()
    assert decision.safe_mask.all()  # every value is equal: every action is equally safe
    assert decision.actions.tolist() == [8]  # and the goal head decides, not the empty-set fallback


# ----------------------------------------------------------------------------- margin rules: indifference-aware
def test_margin_thresholds():
    decision = decide("margin:0.25")
    np.testing.assert_allclose(decision.threshold, [-0.25, -0.25])
    assert decision.safe_mask.tolist() == [[False, True, True, False], [True, True, False, True]]
    assert decision.actions.tolist() == [1, 1]
    both = decide("mean-margin:0.25")  # min(mean, max - tau): [-0.4, -0.125] against [-0.25, -0.25]
    np.testing.assert_allclose(both.threshold, [-0.4, -0.25])
    assert both.safe_mask.tolist() == [[False, True, True, True], [True, True, False, True]]
    assert decide("margin:5").safe_mask.all() and not decide("margin:5").overridden.any()


def test_penalty_relative_margin_keeps_every_action_until_a_penalty_is_seen():
    rule = ThresholdRule("margin:10%")
    assert rule.relative and rule.margin == float("inf")
    decision = safe_greedy(Q_GOAL, Q_SAFETY, rule)
    assert decision.safe_mask.all() and decision.actions.tolist() == [0, 1]  # plain argmax of the total
    assert safe_actions(Q_GOAL, Q_SAFETY, rule).tolist() == [0, 1]
    rule.penalty_scale = 2.5  # the largest penalty seen: tau = 10% of 2.5
    assert rule.margin == pytest.approx(0.25)
    assert safe_greedy(Q_GOAL, Q_SAFETY, rule).safe_mask.tolist() == decide("margin:0.25").safe_mask.tolist()
    rule.set("mean-margin:10%")  # the scale belongs to the rule object, not to the spec
    assert rule.margin == pytest.approx(0.25) and rule.spec == "mean-margin:10%"


@pytest.mark.parametrize(
    "spec", ["margin:-0.1", "margin:x", "margin:inf", "margin:", "mean-margin:-5%", "margin:5%%", "margins:1"]
)
def test_bad_margin_specs(spec):
    with pytest.raises(ValueError, match="safety_threshold"):
        ThresholdRule(spec)


def test_set_validates_before_changing_the_rule():
    rule = ThresholdRule("margin:0.1")
    with pytest.raises(ValueError, match="safety_threshold"):
        rule.set("margin:-1")
    assert rule.spec == "margin:0.1" and rule.margin == 0.1


@pytest.mark.parametrize("returned", ["low", None, [0.1, "x"], th.tensor([True, False]), np.array(["a", "b"])])
def test_callable_threshold_of_the_wrong_type(returned):
    with pytest.raises(TypeError, match="callable safety_threshold must return a real number"):
        decide(lambda q: returned)


values = st.floats(-10, 10, allow_nan=False, width=32)


@settings(max_examples=examples(200), deadline=None)
@given(
    base=values,
    noise=st.lists(st.floats(0, 1, width=32), min_size=2, max_size=9),
    tau=st.floats(0.01, 1.0),
    spec=st.sampled_from(["margin:{}", "mean-margin:{}"]),
    q_goal=st.lists(values, min_size=9, max_size=9),
)
def test_indifferent_safety_values_keep_every_action(base, noise, tau, spec, q_goal):
    """Safety values that differ by less than tau (noise) exclude nothing: the goal head decides alone."""
    n = len(noise)
    q_safety = th.tensor([[base + 0.99 * tau * x for x in noise]])  # spread < tau
    q_goal_t = th.tensor([q_goal[:n]])
    decision = safe_greedy(q_goal_t, q_safety, ThresholdRule(spec.format(tau)))
    assert decision.safe_mask.all()
    assert decision.actions.item() == (q_goal_t + q_safety).argmax().item()


@settings(max_examples=examples(300), deadline=None)
@given(
    q_safety=st.lists(values, min_size=2, max_size=9),
    q_goal=st.lists(st.floats(-1e3, 1e3, allow_nan=False, width=32), min_size=9, max_size=9),
    tau=st.floats(0.0, 2.0),
)
def test_a_clearly_unsafe_action_is_never_chosen(q_safety, q_goal, tau):
    """Whatever the goal head says, an action more than tau below the safest is never taken by "margin:tau";
    "mean-margin:tau" never takes one that is also below the mean."""
    n = len(q_safety)
    safety, goal = th.tensor([q_safety]), th.tensor([q_goal[:n]])
    best = safety.max().item()
    chosen = safe_actions(goal, safety, ThresholdRule(f"margin:{tau}")).item()
    assert safety[0, chosen].item() >= best - tau - 1e-5 * max(1.0, abs(best))
    chosen = safe_actions(goal, safety, ThresholdRule(f"mean-margin:{tau}")).item()
    value = safety[0, chosen].item()
    assert value >= safety.mean().item() - 1e-5 * max(1.0, abs(best)) or value >= best - tau - 1e-5 * max(1.0, abs(best))
    if tau > 0:  # the same margin, as 10% of a largest penalty of 10 tau
        relative = ThresholdRule("margin:10%")
        relative.penalty_scale = 10 * tau
        chosen = safe_actions(goal, safety, relative).item()
        assert safety[0, chosen].item() >= best - tau - 1e-5 * max(1.0, abs(best))
