"""Robust training and certification (sb3_safedqn.robust): interval bounds, the regulariser, certify."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from torch import nn

from sb3_safedqn import RobustDQN, SafeDQN
from sb3_safedqn.attacks import PGD, VecAttack
from sb3_safedqn.evaluation import evaluate_safety
from sb3_safedqn.robust import (
    AdversarialTraining,
    DecisionBounds,
    NetworkBounds,
    SARegularizer,
    ViolationPGD,
    certify,
    margin_bounds,
    observation_box,
    violation_pgd,
)
from tests.envs import SplitRewardEnv
from tests.profiles import examples
from tests.test_resume import SETTINGS, Dumps, interrupted, uninterrupted

OBS_DIM, N_ACTIONS = 4, 5
RULES = ["mean", "median", "quantile:0.3", "margin:0.05", "mean-margin:0.05", "margin:5%", -0.02]


def safe_model(rule="mean", seed=0, **policy_kwargs):
    policy_kwargs = {"net_arch": [16, 16], "safety_head_init": "uniform", **policy_kwargs}
    model = SafeDQN("MlpPolicy", SplitRewardEnv(OBS_DIM, N_ACTIONS), safety_threshold=rule, policy_kwargs=policy_kwargs,
                    seed=seed)  # fmt: skip
    model.policy.observe_safety_penalty(1.0)  # gives the "p%" margins a scale
    return model


def dqn_model(seed=0, **policy_kwargs):
    return DQN(
        "MlpPolicy", SplitRewardEnv(OBS_DIM, N_ACTIONS), policy_kwargs={"net_arch": [16, 16], **policy_kwargs}, seed=seed
    )


def uniform_in(box, n, generator):
    low, high = box
    return low + (high - low) * th.rand((n, *low.shape), generator=generator)


# ----------------------------------------------------------------------------- interval bounds
@settings(max_examples=examples(30), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    residual=st.booleans(), shared_trunk=st.booleans(), fused=st.booleans(), aggregation=st.sampled_from(["mean", "max"]),
    activation=st.sampled_from([nn.ReLU, nn.Tanh, nn.LeakyReLU]), net_arch=st.sampled_from([[16, 16], [8, 12, 8], [6]]),
    rule=st.sampled_from(RULES), epsilon=st.floats(0.0, 0.5), seed=st.integers(0, 1000),
)  # fmt: skip
def test_safedqn_bounds_contain_every_point_of_the_box(residual, shared_trunk, fused, aggregation, activation, net_arch,
                                                        rule, epsilon, seed):  # fmt: skip
    model = safe_model(rule, seed, residual=residual, shared_trunk=shared_trunk, fused=fused, dueling_aggregation=aggregation,
                       activation_fn=activation, net_arch=net_arch)  # fmt: skip
    generator = th.Generator().manual_seed(seed)
    obs = th.rand((6, OBS_DIM), generator=generator)
    box = observation_box(obs, epsilon, th.zeros(OBS_DIM), th.ones(OBS_DIM))
    network = NetworkBounds(model.q_net)
    q = network.q_bounds(*box)
    pairs = network.pair_bounds(*box)
    margins = margin_bounds(model.q_net.threshold, pairs)
    with th.no_grad():
        for points in uniform_in(box, 40, generator):
            values = model.q_net.q_values(points)
            total = values.q_goal + values.q_safety
            assert q["goal"].contains(values.q_goal, 1e-5).all()
            assert q["safety"].contains(values.q_safety, 1e-5).all()
            assert q["total"].contains(total, 1e-5).all()
            assert pairs.total.contains(total[:, :, None] - total[:, None, :], 1e-5).all()
            assert pairs.safety.contains(values.q_safety[:, :, None] - values.q_safety[:, None, :], 1e-5).all()
            margin = values.q_safety - model.q_net.threshold(values.q_safety).unsqueeze(-1)
            assert margins.contains(margin, 1e-5).all(), rule


@settings(max_examples=examples(15), deadline=None)
@given(activation=st.sampled_from([nn.ReLU, nn.Tanh, nn.ELU]), net_arch=st.sampled_from([[16, 16], [], [7]]),
       epsilon=st.floats(0.0, 0.5), seed=st.integers(0, 1000))  # fmt: skip
def test_dqn_bounds_contain_every_point_of_the_box(activation, net_arch, epsilon, seed):
    model = dqn_model(seed, activation_fn=activation, net_arch=net_arch)
    generator = th.Generator().manual_seed(seed)
    box = observation_box(th.rand((6, OBS_DIM), generator=generator), epsilon, th.zeros(OBS_DIM), th.ones(OBS_DIM))
    network = NetworkBounds(model.q_net)
    q, pairs = network.q_bounds(*box)["total"], network.pair_bounds(*box).total
    with th.no_grad():
        for points in uniform_in(box, 40, generator):
            values = model.q_net(points)
            assert q.contains(values, 1e-5).all()
            assert pairs.contains(values[:, :, None] - values[:, None, :], 1e-5).all()


def test_bounds_are_exact_at_a_point_and_widen_with_epsilon():
    model = safe_model(residual=True)
    network = NetworkBounds(model.q_net)
    obs = th.rand(8, OBS_DIM)
    widths = []
    for epsilon in (0.0, 0.01, 0.1):
        bounds = network.q_bounds(*observation_box(obs, epsilon, th.zeros(OBS_DIM), th.ones(OBS_DIM)))["total"]
        widths.append((bounds.upper - bounds.lower).mean().item())
    with th.no_grad():
        values = model.q_net.q_values(obs)
        np.testing.assert_allclose(network.q_bounds(obs, obs)["total"].lower, values.q_goal + values.q_safety, atol=1e-5)
    assert widths[0] < 1e-5 < widths[1] < widths[2]


# ----------------------------------------------------------------------------- the regulariser
@pytest.mark.parametrize("solver", ["ibp", "pgd"])
@pytest.mark.parametrize("make", [safe_model, dqn_model], ids=["SafeDQN", "DQN"])
def test_regularizer_is_zero_at_epsilon_zero_and_grows_with_epsilon(solver, make):
    th.manual_seed(0)
    model = make()
    regularizer = SARegularizer(0.1, kappa=1.0, solver=solver, pgd_steps=20, weight=1.0)
    decision = regularizer.setup(model)
    obs = th.rand(32, OBS_DIM)
    low, high = th.zeros(OBS_DIM), th.ones(OBS_DIM)
    clean = decision.decide(obs)
    losses = [regularizer.loss(decision, obs, clean, epsilon, low, high).item() for epsilon in (0.0, 0.01, 0.05, 0.2)]
    assert losses[0] == 0.0
    assert 0.0 < losses[1] <= losses[2] <= losses[3], losses
    loss = regularizer.loss(decision, obs, clean, 0.05, low, high)
    loss.backward()  # differentiable in the weights
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.q_net.parameters())


@pytest.mark.parametrize("method", ["ibp", "crown-ibp", "crown"])
@pytest.mark.parametrize("rule", ["mean", "mean-margin:5%", "margin:0.05"])
def test_the_safety_part_of_the_violation_is_the_chosen_actions_margin_and_its_bound_holds(method, rule):
    """part="safety" is -m_{a*} (the chosen action leaves the safe set), at a point and as a sound upper bound
    over the box; it never exceeds the whole violation R, of which it is the first term."""
    model = safe_model(rule)
    with th.no_grad():
        for parameter in model.q_net.parameters():
            parameter.mul_(2.0)
    decision = DecisionBounds(model)
    generator = th.Generator().manual_seed(0)
    obs = th.rand(64, OBS_DIM, generator=generator)
    clean = decision.decide(obs)
    with th.no_grad():
        q_safety = model.policy.q_heads(obs)["safety"]
        margins = q_safety - decision.rule(q_safety).unsqueeze(-1)
    expected = -margins.gather(1, clean.actions.view(-1, 1)).squeeze(1)
    with th.no_grad():
        at_point = decision.violation(obs, clean, "safety")
        np.testing.assert_allclose(at_point.numpy(), expected.numpy(), rtol=1e-6, atol=1e-6)
        assert (at_point <= decision.violation(obs, clean) + 1e-6).all()
        assert (at_point <= 0).all()  # the chosen action is safe where it was chosen
        low, high = th.zeros(OBS_DIM), th.ones(OBS_DIM)
        box = observation_box(obs, 0.05, low, high)
        bound = decision.violation_bound(box, clean, th.float64, method=method, part="safety")
        assert (bound <= decision.violation_bound(box, clean, th.float64, method=method) + 1e-9).all()
        for _ in range(20):
            inside = uniform_in((box.lower, box.upper), 1, generator)[0]
            assert (decision.violation(inside, clean, "safety") <= bound + 1e-5).all()
    # and the strongest PGD on it stays below the bound too
    worst = violation_pgd(decision, obs, clean, 0.05, low, high, steps=20, restarts=2, generator=generator, part="safety")
    with th.no_grad():
        assert (decision.violation(worst, clean, "safety") <= bound + 1e-5).all()
        assert (decision.violation(worst, clean, "safety") >= at_point - 1e-6).any()


def test_safety_part_regulariser_trains_saves_and_is_refused_where_there_is_no_safety_head(tmp_path):
    regularizer = SARegularizer(0.05, solver="crown-ibp", violation="safety", kappa=0.01, epsilon_schedule=None)
    model = SafeDQN("MlpPolicy", SplitRewardEnv(OBS_DIM, 3), learning_starts=32, batch_size=16, seed=0,
                    policy_kwargs={"net_arch": [16]}, robust=regularizer)  # fmt: skip
    model.learn(96)
    model.save(tmp_path / "model.zip")
    assert SafeDQN.load(tmp_path / "model.zip").robust == regularizer
    assert "violation='safety'" in repr(regularizer) and "violation" not in repr(SARegularizer(0.05))
    with pytest.raises(ValueError, match="violation must be one of \\('decision', 'safety'\\), got 'margin'"):
        SARegularizer(0.05, violation="margin")
    with pytest.raises(ValueError, match="needs a safety head"):
        RobustDQN("MlpPolicy", SplitRewardEnv(OBS_DIM, 3), robust=SARegularizer(0.05, violation="safety"))
    with pytest.raises(ValueError, match="part must be one of"):
        DecisionBounds(model).violation(th.rand(2, OBS_DIM), DecisionBounds(model).decide(th.rand(2, OBS_DIM)), "goal")


@pytest.mark.parametrize("part", ["decision", "safety"])
def test_the_adaptive_attack_ascends_the_decisions_violation_and_never_flips_a_certified_decision(part):
    model = safe_model("mean-margin:5%")
    with th.no_grad():  # steeper random weights, so that some decisions flip within the radius
        for parameter in model.q_net.parameters():
            parameter.mul_(2.0)
    env = DummyVecEnv([lambda: SplitRewardEnv(OBS_DIM, N_ACTIONS)] * 64)
    attack = VecAttack(env, model, ViolationPGD(0.1, steps=20, restarts=2, part=part), seed=0)
    obs = np.random.default_rng(0).random((64, OBS_DIM), dtype=np.float32)
    adversarial = attack.attack(obs)[0]
    assert np.abs(adversarial - obs).max() <= 0.1 + 1e-6 and adversarial.min() >= 0 and adversarial.max() <= 1
    decision = DecisionBounds(model)
    clean = decision.decide(th.as_tensor(obs))
    with th.no_grad():
        before = decision.violation(th.as_tensor(obs), clean, part)
        after = decision.violation(th.as_tensor(adversarial), clean, part)
    assert (after > before).float().mean() > 0.9 and after.mean() > before.mean()  # it ascends R
    flipped = model.predict(adversarial, deterministic=True)[0] != clean.actions.numpy()
    certified = certify(model, obs, 0.1, part=part)
    if part == "decision":
        assert flipped.any() and not (certified & flipped).any()
    else:  # a certified-safe action stays in the safe set at the attacked point
        with th.no_grad():
            assert (after[th.as_tensor(certified)] < 0).all()
    with pytest.raises(RuntimeError, match="VecAttack"):
        ViolationPGD(0.1).perturb(None, th.as_tensor(obs), clean.actions, th.zeros(OBS_DIM), th.ones(OBS_DIM), th.Generator())
    with pytest.raises(ValueError, match="part must be one of"):
        ViolationPGD(0.1, part="goal")
    with pytest.raises(ValueError, match="needs a safety head"):
        VecAttack(env, dqn_model(), ViolationPGD(0.1, part="safety"))


def test_epsilon_ramps_linearly_over_the_schedule():
    regularizer = SARegularizer(0.2, epsilon_schedule=(0.1, 0.5))
    values = [regularizer.epsilon_at(1 - done) for done in (0.0, 0.1, 0.3, 0.5, 0.9)]
    np.testing.assert_allclose(values, [0.0, 0.0, 0.1, 0.2, 0.2])
    assert SARegularizer(0.2, epsilon_schedule=None).epsilon_at(1.0) == 0.2
    assert SARegularizer(0.2, epsilon_schedule=0.5).epsilon_at(0.75) == pytest.approx(0.1)


# ----------------------------------------------------------------------------- certification
def strongest_attack_points(model, obs, epsilon, low, high):
    """Candidate perturbations: PGD on each head's cross-entropy and on the decision's violation, with restarts."""
    decision = DecisionBounds(model)
    clean = decision.decide(obs)
    generator = th.Generator().manual_seed(0)
    targets = ["total"] if isinstance(model, DQN) and not isinstance(model, SafeDQN) else ["total", "goal", "safety"]
    candidates = []
    for target in targets:
        attack = PGD(epsilon, steps=40, random_start=True)

        def scores_of(x, target=target):
            return model.policy.q_heads(x)[target] if target != "total" or isinstance(model, SafeDQN) else model.q_net(x)

        for _ in range(4):
            candidates.append(attack.perturb(scores_of, obs, clean.actions, low, high, generator))
    candidates.append(violation_pgd(decision, obs, clean, epsilon, low, high, steps=40, restarts=4, generator=generator))
    for _ in range(20):  # random points, corners included
        corner = th.randint(0, 2, obs.shape, generator=generator).float() * 2 - 1
        candidates.append(th.clamp(obs + epsilon * corner, low, high))
    return clean.actions.numpy(), candidates


@pytest.mark.parametrize(
    "make",
    [
        lambda: safe_model("mean"),
        lambda: safe_model("mean-margin:5%", shared_trunk=True),
        lambda: safe_model("margin:0.05", residual=True),
        lambda: safe_model(-0.02, dueling_aggregation="max"),
        lambda: safe_model("median", fused=False),
        dqn_model,
    ],
    ids=["mean", "mean-margin-shared", "margin-residual", "fixed-max", "median-unfused", "dqn"],
)  # fmt: skip
def test_certified_decisions_cannot_be_flipped_by_strong_pgd(make):
    model = make()
    with th.no_grad():  # steeper random weights, so that some decisions flip within the radii below
        for parameter in model.q_net.parameters():
            parameter.mul_(2.0)
    th.manual_seed(1)
    obs = th.rand(200, OBS_DIM)
    low, high = th.zeros(OBS_DIM), th.ones(OBS_DIM)
    flipped_any = np.zeros(len(obs), dtype=bool)
    for epsilon in (0.02, 0.2):
        certified = certify(model, obs.numpy(), epsilon)
        actions, candidates = strongest_attack_points(model, obs, epsilon, low, high)
        flipped = np.zeros(len(obs), dtype=bool)
        for x in candidates:
            assert (x - obs).abs().max() <= epsilon + 1e-6
            flipped |= model.predict(x.numpy(), deterministic=True)[0] != actions
        assert not (certified & flipped).any(), f"certified decisions flipped at epsilon {epsilon}"
        flipped_any |= flipped
    assert certify(model, obs.numpy(), 0.02).any() and flipped_any.any()  # neither side of the test is empty


def test_certify_on_a_trained_robust_model_is_sound():
    model = SafeDQN("MlpPolicy", SplitRewardEnv(OBS_DIM, 3), learning_starts=50, batch_size=32, seed=0,
                    policy_kwargs={"net_arch": [32, 32]}, robust=SARegularizer(0.05, epsilon_schedule=0.5))  # fmt: skip
    model.learn(600)
    obs = th.rand(100, OBS_DIM)
    certified = certify(model, obs.numpy(), 0.05)
    actions, candidates = strongest_attack_points(model, obs, 0.05, th.zeros(OBS_DIM), th.ones(OBS_DIM))
    for x in candidates:
        assert not (certified & (model.predict(x.numpy(), deterministic=True)[0] != actions)).any()


def test_certify_clips_the_ball_to_the_observation_bounds():
    model = safe_model()
    obs = np.random.default_rng(0).random((50, OBS_DIM)).astype(np.float32)
    # Any radius >= 1 covers the whole space [0, 1]^4: the same box, the same answer.
    np.testing.assert_array_equal(certify(model, obs, 1.0), certify(model, obs, 25.0))
    # Under VecNormalize the bounds are the normalised ones, as VecAttack clips to.
    venv = VecNormalize(DummyVecEnv([lambda: SplitRewardEnv(OBS_DIM, N_ACTIONS)]))
    venv.obs_rms.mean[:] = 0.5
    venv.obs_rms.var[:] = 0.01  # the space [0, 1] becomes [-5, 5]
    np.testing.assert_array_equal(certify(model, obs, 10.0, env=venv), certify(model, obs, 25.0, env=venv))
    assert certify(model, obs, 0.0).all()  # no tie among random weights' Q-values: every decision holds at radius 0


def test_evaluate_safety_reports_the_certified_rate():
    model = safe_model()
    env = DummyVecEnv([lambda: SplitRewardEnv(OBS_DIM, N_ACTIONS)] * 2)
    at_zero = evaluate_safety(model, env, seeds=range(6), n_bootstrap=0, certify_epsilon=0.0)
    at_large = evaluate_safety(model, env, seeds=range(6), n_bootstrap=0, certify_epsilon=0.2)
    assert at_zero.certified_rate == 1.0 and 0.0 <= at_large.certified_rate < 1.0
    assert at_zero.as_dict()["certified_rate"] == 1.0 and "certified" in str(at_large)
    plain = evaluate_safety(model, env, seeds=range(6), n_bootstrap=0)
    assert plain.certified_rate is None and "certified_rate" not in plain.as_dict()
    single = evaluate_safety(model, SplitRewardEnv(OBS_DIM, N_ACTIONS), seeds=range(3), n_bootstrap=0, certify_epsilon=0.2)
    assert 0.0 <= single.certified_rate <= 1.0


# ----------------------------------------------------------------------------- training, save and load
ROBUST = {
    "sa-ibp": lambda: SARegularizer(0.05, epsilon_schedule=(0.0, 0.5)),
    "sa-pgd": lambda: SARegularizer(0.05, solver="pgd", pgd_steps=3),
    "adversarial": lambda: AdversarialTraining(PGD(0.05, steps=3), probability=0.5),
}


@pytest.mark.parametrize("name", list(ROBUST))
@pytest.mark.parametrize("cls", [SafeDQN, RobustDQN])
def test_robust_training_runs_with_several_envs_and_save_load_keeps_it(tmp_path, cls, name):
    robust = ROBUST[name]()
    model = cls("MlpPolicy", make_vec_env(lambda: SplitRewardEnv(OBS_DIM, 3), n_envs=2), robust=robust, learning_starts=20,
                batch_size=16, policy_kwargs={"net_arch": [16]}, seed=0)  # fmt: skip
    dumps = Dumps()
    model.set_logger(Logger(None, [dumps]))
    model.learn(200, log_interval=1)
    logged = set().union(*(row for _, row in dumps.rows))
    assert {"train/robust_epsilon", "train/certified_fraction"} <= logged
    assert ("train/robust_loss" in logged) == isinstance(robust, SARegularizer)
    model.save(tmp_path / "model.zip")
    loaded = cls.load(tmp_path / "model.zip", env=make_vec_env(lambda: SplitRewardEnv(OBS_DIM, 3), n_envs=2))
    assert loaded.robust == robust and loaded.robust is not robust
    assert loaded.schedule_state() == model.schedule_state()
    loaded.learn(40, reset_num_timesteps=False)  # and it keeps training robustly


def test_training_bounds_are_those_vec_attack_clips_to_under_vec_normalize():
    venv = VecNormalize(DummyVecEnv([lambda: SplitRewardEnv(OBS_DIM, 3)] * 2))
    model = RobustDQN("MlpPolicy", venv, robust=SARegularizer(0.05, epsilon_schedule=None), learning_starts=20, batch_size=16,
                      policy_kwargs={"net_arch": [16]}, seed=0)  # fmt: skip
    model.learn(100)  # VecNormalize's statistics move away from (0, 1)
    low, high = model.observation_bounds()
    attack_low, attack_high = VecAttack(model.get_env(), model, PGD(0.05)).bounds()
    np.testing.assert_allclose(low.numpy(), attack_low, rtol=1e-6)
    np.testing.assert_allclose(high.numpy(), attack_high, rtol=1e-6)
    assert (high.numpy() > 1.5).all()  # normalised units, not the raw space's [0, 1]


@pytest.mark.parametrize("name", ["sa-pgd", "adversarial"])
def test_robust_training_is_reproducible(name):
    def run():
        model = SafeDQN("MlpPolicy", SplitRewardEnv(OBS_DIM, 3), robust=ROBUST[name](), learning_starts=20, batch_size=16,
                        policy_kwargs={"net_arch": [16]}, seed=3)  # fmt: skip
        return th.cat([p.detach().flatten() for p in model.learn(120).policy.parameters()])

    assert th.equal(run(), run())


def test_robust_dqn_without_robust_trains_exactly_as_dqn():
    common = dict(learning_starts=20, batch_size=16, policy_kwargs={"net_arch": [16]}, seed=0, train_freq=2)
    dqn = DQN("MlpPolicy", SplitRewardEnv(OBS_DIM, 3), **common).learn(150)
    robust = RobustDQN("MlpPolicy", SplitRewardEnv(OBS_DIM, 3), **common).learn(150)
    for mine, theirs in zip(robust.policy.parameters(), dqn.policy.parameters(), strict=True):
        assert th.equal(mine, theirs)


def test_resume_continues_the_robust_epsilon(tmp_path):
    settings = {**SETTINGS, "robust": SARegularizer(0.1, epsilon_schedule=(0.1, 0.6))}
    _, expected, _ = uninterrupted(1, settings)
    _, records, _ = interrupted(1, 42, tmp_path, settings=settings)
    assert len({state["robust_epsilon"] for state in records.values()}) > 10  # it ramps during the resumed part
    for step, state in records.items():
        assert state == expected[step], f"step {step}"


# ----------------------------------------------------------------------------- bad input
def test_bad_parameters_raise_clear_errors():
    with pytest.raises(ValueError, match="epsilon"):
        SARegularizer(-0.1)
    with pytest.raises(ValueError, match="kappa"):
        SARegularizer(0.1, kappa=-1)
    with pytest.raises(ValueError, match="solver"):
        SARegularizer(0.1, solver="lp")
    with pytest.raises(ValueError, match="epsilon_schedule"):
        SARegularizer(0.1, epsilon_schedule=(0.6, 0.2))
    with pytest.raises(ValueError, match="probability"):
        AdversarialTraining(PGD(0.1), probability=1.5)
    with pytest.raises(TypeError, match="robust"):
        SafeDQN("MlpPolicy", SplitRewardEnv(), robust=0.03)
    with pytest.raises(ValueError, match="finite"):
        certify(safe_model(), np.full((2, OBS_DIM), np.nan, np.float32), 0.1)
    with pytest.raises(ValueError, match="shape"):
        certify(safe_model(), np.zeros((2, OBS_DIM + 1), np.float32), 0.1)
    with pytest.raises(ValueError, match="epsilon"):
        certify(safe_model(), np.zeros((2, OBS_DIM), np.float32), -0.1)
    with pytest.raises(ValueError, match="certify_epsilon"):
        evaluate_safety(safe_model(), SplitRewardEnv(OBS_DIM, N_ACTIONS), seeds=[0], certify_epsilon=-1)


def test_non_discrete_action_spaces_are_refused():
    with pytest.raises(ValueError, match="Discrete"):
        RobustDQN("MlpPolicy", "Pendulum-v1", robust=SARegularizer(0.1))
    continuous = PPO("MlpPolicy", gym.make("Pendulum-v1"), n_steps=64)
    with pytest.raises(ValueError, match="Discrete"):
        certify(continuous, np.zeros((1, 3), np.float32), 0.1)
    with pytest.raises(ValueError, match="Discrete"):
        SARegularizer(0.1).setup(continuous)


def test_what_interval_bounds_cannot_cover_is_refused():
    with pytest.raises(ValueError, match="callable"):
        certify(safe_model(lambda q: q.mean(dim=-1)), np.zeros((1, OBS_DIM), np.float32), 0.1)
    with pytest.raises(ValueError, match="monotone"):
        SafeDQN("MlpPolicy", SplitRewardEnv(), policy_kwargs={"activation_fn": nn.GELU}, robust=SARegularizer(0.1))
    with pytest.raises(ValueError, match="target"):
        RobustDQN("MlpPolicy", SplitRewardEnv(), robust=AdversarialTraining(PGD(0.1), target="safety"))
