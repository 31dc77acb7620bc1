"""SafeDQN's worst-case safety rule (``robust_selection``): its guarantee, its consistency across the API, save/load."""

import numpy as np
import pytest
import torch as th
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_safedqn import SafeDQN
from sb3_safedqn.attacks import PGD, Uniform, VecAttack
from sb3_safedqn.common.safety import GOAL, SAFETY
from sb3_safedqn.evaluation import evaluate_safety
from sb3_safedqn.robust import SARegularizer, WorstCaseSafety
from tests.envs import SplitRewardEnv
from tests.profiles import examples
from tests.test_robust import N_ACTIONS, OBS_DIM, RULES, safe_model


def steep(model):
    with th.no_grad():  # steeper random weights, so that safe sets change within the radii below
        for parameter in model.q_net.parameters():
            parameter.mul_(2.0)
    return model


def plain_safe_set(model, obs):
    with th.no_grad():
        decision, _ = model.policy.decide(th.as_tensor(obs))
    return decision.safe_mask.numpy()


def margin_ascent(model, obs, epsilon, steps=30, seed=0):
    """Points in the ball around obs that push down each action's margin to the threshold (one PGD per action)."""
    generator = th.Generator().manual_seed(seed)
    x0 = th.as_tensor(obs)
    points = []
    for action in range(N_ACTIONS):
        x = x0 + epsilon * (2 * th.rand(x0.shape, generator=generator) - 1)
        for _ in range(steps):
            x.requires_grad_(True)
            q, _ = model.q_net.stacked_q_values(x)
            margin = q[SAFETY][:, action] - model.q_net.threshold(q[SAFETY])
            (gradient,) = th.autograd.grad(margin.sum(), x)
            x = (x.detach() - 2.5 * epsilon / steps * gradient.sign()).clamp(x0 - epsilon, x0 + epsilon)
        points.append(x.detach().numpy())
    return points


# ----------------------------------------------------------------------------- the guarantee
@settings(max_examples=examples(12), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rule=st.sampled_from(RULES), method=st.sampled_from(["ibp", "crown"]), epsilon=st.sampled_from([0.02, 0.1]),
       residual=st.booleans(), seed=st.integers(0, 100))  # fmt: skip
def test_the_action_at_an_attacked_observation_is_safe_at_the_true_one(rule, method, epsilon, residual, seed):
    """For the true x and any x' within epsilon (random points, corners, PGD on every margin), the rule at x'
    takes an action in the safety rule's safe set at x, unless no action was worst-case safe at x'."""
    model = steep(safe_model(rule, seed, residual=residual))
    model.robust_selection = WorstCaseSafety(epsilon, method)
    rng = np.random.default_rng(seed)
    true = rng.random((40, OBS_DIM)).astype(np.float32)
    safe_at_true = plain_safe_set(model, true)
    shown = [true + epsilon * rng.uniform(-1, 1, true.shape).astype(np.float32) for _ in range(5)]
    shown += [true + epsilon * rng.choice([-1.0, 1.0], true.shape).astype(np.float32) for _ in range(5)]
    shown += margin_ascent(model, true, epsilon, seed=seed)
    for x in shown:
        actions = model.predict(x, deterministic=True)[0]
        explanation = model.explain(x)
        guaranteed = explanation.worst_case_safe.any(axis=1)
        assert safe_at_true[np.arange(len(x)), actions][guaranteed].all()
        # and where nothing is worst-case safe, the action is the one with the best worst-case safety value
        fallback = ~guaranteed
        np.testing.assert_array_equal(actions[fallback], explanation.safety_lower[fallback].argmax(axis=1))


def test_at_radius_zero_it_is_the_safety_rule_and_its_safe_set_shrinks_as_the_radius_grows():
    model = safe_model("mean")
    obs = np.random.default_rng(0).random((200, OBS_DIM)).astype(np.float32)
    plain = model.predict(obs, deterministic=True)[0]
    for method in ("crown", "ibp"):
        model.robust_selection = WorstCaseSafety(0.0, method)
        np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], plain)
    safe_sets = []
    for epsilon in (0.0, 0.01, 0.05, 0.2):
        model.robust_selection = WorstCaseSafety(epsilon, "ibp")
        safe_sets.append(model.explain(obs).worst_case_safe)
    plain_set = plain_safe_set(model, obs)
    assert not (safe_sets[0] & ~plain_set).any()  # x' is in its own ball: worst-case safe implies safe at x'
    for smaller, larger in zip(safe_sets, safe_sets[1:], strict=False):
        assert not (larger & ~smaller).any()  # IBP's bounds are inclusion-monotone
    assert safe_sets[-1].sum() < safe_sets[1].sum()


def test_crown_keeps_every_action_ibp_keeps_worst_case_safe():
    model = steep(safe_model("mean-margin:5%"))
    obs = np.random.default_rng(1).random((200, OBS_DIM)).astype(np.float32)
    model.robust_selection = WorstCaseSafety(0.05, "ibp")
    by_ibp = model.explain(obs)
    model.robust_selection = WorstCaseSafety(0.05, "crown")
    by_crown = model.explain(obs)
    assert not (by_ibp.worst_case_safe & ~by_crown.worst_case_safe).any()
    assert by_crown.worst_case_safe.sum() > by_ibp.worst_case_safe.sum()
    assert (by_crown.margin_lower >= by_ibp.margin_lower - 1e-6).all()


def test_under_vec_normalize_the_radius_is_in_the_units_the_model_sees():
    """An attack at epsilon in normalised units (VecAttack sits outside VecNormalize) never moves the rule's action
    out of the clean observation's safe set where the rule had a worst-case safe action."""
    venv = VecNormalize(DummyVecEnv([lambda: SplitRewardEnv(OBS_DIM, N_ACTIONS)] * 4), norm_reward=False)
    model = SafeDQN("MlpPolicy", venv, safety_threshold="mean", learning_starts=20, batch_size=16, seed=0,
                    policy_kwargs={"net_arch": [16, 16], "safety_head_init": "uniform"}, robust_selection=0.05)  # fmt: skip
    model.learn(200)
    venv.training = False
    assert (venv.obs_rms.var < 0.5).all()  # the normalised units differ from the raw ones
    attack = VecAttack(venv, model, PGD(0.05, steps=10), target="safety", seed=0)
    clean = venv.reset()
    for _ in range(20):
        attacked, _, _ = attack.attack(clean)
        assert np.abs(attacked - clean).max() <= 0.05 + 1e-6
        actions = model.predict(attacked, deterministic=True)[0]
        guaranteed = model.explain(attacked).worst_case_safe.any(axis=1)
        assert plain_safe_set(model, clean)[np.arange(len(clean)), actions][guaranteed].all()
        clean, *_ = venv.step(actions)


# ----------------------------------------------------------------------------- one rule across the API
def test_predict_explain_exploration_and_the_attacks_all_act_by_the_rule():
    model = steep(safe_model("mean"))
    model.robust_selection = 0.1
    obs = np.random.default_rng(2).random((100, OBS_DIM)).astype(np.float32)
    actions = model.predict(obs, deterministic=True)[0]
    explanation = model.explain(obs)
    np.testing.assert_array_equal(explanation.action, actions)
    assert explanation.worst_case_epsilon == 0.1 and explanation.margin_lower.shape == (100, N_ACTIONS)
    assert (explanation.safety_lower <= explanation.q_safety + 1e-6).all()
    assert (explanation.q_safety <= explanation.safety_upper + 1e-6).all()
    with th.no_grad():
        _, attack_actions = model.policy.q_heads_and_actions(th.as_tensor(obs))
    np.testing.assert_array_equal(attack_actions.numpy(), actions)  # VecAttack reuses these for the rows it leaves alone
    model.exploration_rate = 0.0
    np.testing.assert_array_equal(model.predict(obs, deterministic=False)[0], actions)
    model.safe_exploration, model.exploration_rate = True, 1.0
    for _ in range(5):  # safe exploration draws from the worst-case safe set (all actions where it is empty)
        drawn = model.predict(obs, deterministic=False)[0]
        allowed = explanation.worst_case_safe | ~explanation.worst_case_safe.any(axis=1, keepdims=True)
        assert allowed[np.arange(len(obs)), drawn].all()
    single = model.explain(obs[0])
    assert single.action == actions[0] and single.worst_case_safe.shape == (N_ACTIONS,)
    model.robust_selection = None
    assert model.explain(obs).margin_lower is None


def test_evaluation_under_an_attack_that_never_fires_acts_by_the_rule():
    """VecAttack hands evaluation the clean decisions it computed (q_heads_and_actions): they are the rule's."""
    model = steep(safe_model("mean"))
    env = DummyVecEnv([lambda: SplitRewardEnv(OBS_DIM, N_ACTIONS)] * 2)
    plain = evaluate_safety(model, env, seeds=range(6), n_bootstrap=0)
    model.robust_selection = 0.2
    clean = evaluate_safety(model, env, seeds=range(6), n_bootstrap=0)
    idle = evaluate_safety(model, VecAttack(env, model, PGD(0.2), Uniform(0.0), seed=0), seeds=range(6), n_bootstrap=0)
    assert idle.mean_score == clean.mean_score != plain.mean_score


# ----------------------------------------------------------------------------- on trained models, save and load
def test_it_works_on_a_trained_and_a_fine_tuned_model_and_save_load_keeps_it(tmp_path):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(OBS_DIM, 3), learning_starts=20, batch_size=16, seed=0,
                    policy_kwargs={"net_arch": [16]}).learn(100)  # fmt: skip
    obs = np.random.default_rng(3).random((30, OBS_DIM)).astype(np.float32)
    model.robust_selection = WorstCaseSafety(0.03, "crown")
    acting = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "model.zip")
    loaded = SafeDQN.load(tmp_path / "model.zip")
    assert loaded.robust_selection == WorstCaseSafety(0.03, "crown")
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], acting)
    assert SafeDQN.load(tmp_path / "model.zip", robust_selection=None).robust_selection is None
    plain = SafeDQN.load(tmp_path / "model.zip", env=SplitRewardEnv(OBS_DIM, 3), robust_selection=0.01)
    assert plain.robust_selection == WorstCaseSafety(0.01) == WorstCaseSafety(0.01, "crown")  # a number: CROWN
    plain.fine_tune(60, robust=SARegularizer(0.03, epsilon_schedule=None))
    plain.predict(obs, deterministic=True)
    plain.save(tmp_path / "tuned.zip")
    assert SafeDQN.load(tmp_path / "tuned.zip").robust_selection == WorstCaseSafety(0.01)
    model.robust_selection = None
    model.save(tmp_path / "none.zip")
    assert SafeDQN.load(tmp_path / "none.zip").robust_selection is None


def test_bad_settings_are_refused_clearly():
    with pytest.raises(ValueError, match="epsilon"):
        safe_model().robust_selection = -0.1
    with pytest.raises(ValueError, match="method"):
        WorstCaseSafety(0.1, method="lp")
    with pytest.raises(TypeError, match="robust_selection"):
        safe_model().robust_selection = "0.1"
    with pytest.raises(ValueError, match="callable"):
        safe_model(lambda q: q.mean(dim=-1)).robust_selection = 0.1
    model = safe_model()
    model.robust_selection = 0.1
    with pytest.raises(ValueError, match="callable"):
        model.safety_threshold = lambda q: q.mean(dim=-1)
    assert model.safety_threshold == "mean"  # unchanged
    learned = SafeDQN("MlpPolicy", SplitRewardEnv(OBS_DIM, N_ACTIONS), policy_kwargs={"features_extractor_class": Extractor})
    with pytest.raises(ValueError, match="FlattenExtractor"):
        learned.robust_selection = 0.1
    with pytest.raises(ValueError, match="FlattenExtractor"):
        SafeDQN("MlpPolicy", SplitRewardEnv(OBS_DIM, N_ACTIONS), policy_kwargs={"features_extractor_class": Extractor},
                robust_selection=0.1)  # fmt: skip


class Extractor(BaseFeaturesExtractor):
    """A features extractor with parameters, which the bounds do not cover."""

    def __init__(self, space):
        super().__init__(space, 8)
        self.linear = th.nn.Linear(space.shape[0], 8)

    def forward(self, obs):
        return self.linear(obs)


def test_decisions_are_unchanged_by_the_rule_where_every_action_is_worst_case_safe():
    model = safe_model("margin:5%")
    model.policy.threshold_rule.penalty_scale = 0.0  # before any penalty is seen a p% margin keeps every action safe
    model.robust_selection = 0.5
    obs = np.random.default_rng(4).random((50, OBS_DIM)).astype(np.float32)
    with th.no_grad():
        q, _ = model.q_net.stacked_q_values(th.as_tensor(obs))
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], (q[GOAL] + q[SAFETY]).argmax(dim=1).numpy())


@pytest.mark.parametrize("kwargs", [{}, {"residual": True}, {"shared_trunk": True}, {"dueling_aggregation": "max"},
                                    {"activation_fn": th.nn.Tanh}, {"net_arch": []}], ids=str)  # fmt: skip
def test_the_rules_lean_float32_pass_contains_the_rounding_aware_bounds(kwargs):
    """The rule's IBP pass (float32, end points) against the general rounding-aware one in float64: it contains
    it, so its own float32 arithmetic loses nothing, and its slack is the heads' decision error, twice."""
    model = safe_model("mean", **kwargs)
    with th.no_grad():  # large inputs and weights, so that the rounding is not negligible
        for parameter in model.q_net.parameters():
            parameter.mul_(30.0)
    bounds = WorstCaseSafety(0.1).bounds(model.q_net)
    x = 100 * th.rand(7, OBS_DIM, generator=th.Generator().manual_seed(0))
    low, high = x - 0.1, x + 0.1
    lean, slack = bounds.safety_bounds(low, high)
    aware = bounds.pair_bounds(low.double(), high.double(), th.float64, safety_only=True, rounding=True)
    exact = bounds.pair_bounds(low.double(), high.double(), th.float64, safety_only=True)
    for name in ("safety", "safety_vs_mean", "safety_value"):
        ours, theirs, plain = getattr(lean, name), getattr(aware, name), getattr(exact, name)
        assert (ours.lower.double() <= theirs.lower).all() and (theirs.upper <= ours.upper.double()).all(), name
        if kwargs.get("net_arch") != []:  # the hidden layers' rounding widens them (there are none without hidden layers)
            assert (theirs.lower < plain.lower).any(), name
    member = bounds.safety_member
    boxes = bounds.boxes(low.double(), high.double(), th.float64, slice(member, member + 1), rounding=True)
    expected = 2 * float(bounds.decision_error(low, high, 0.0, boxes, slice(member, member + 1)).amax())
    assert slack == pytest.approx(expected, rel=0.05)
