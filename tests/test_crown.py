"""CROWN bounds (sb3_safedqn.robust.crown): sound as IBP's are, never looser, and the bounds' defects of review.

Soundness is tested as for IBP (tests/test_robust.py): random points and corners of the box, and
PGD on the decision, never leave the bounds; certified decisions never flip.
"""

import numpy as np
import pytest
import torch as th
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3 import DQN
from torch import nn

from sb3_safedqn import RobustDQN, SafeDQN
from sb3_safedqn.robust import DecisionBounds, NetworkBounds, SARegularizer, certify, margin_bounds, observation_box
from sb3_safedqn.robust.crown import member_bounds, relax
from sb3_safedqn.robust.layers import Box, read_network
from tests.envs import SplitRewardEnv
from tests.profiles import examples
from tests.test_robust import N_ACTIONS, OBS_DIM, RULES, dqn_model, safe_model, strongest_attack_points, uniform_in

ACTIVATIONS = [nn.ReLU, nn.LeakyReLU, nn.Tanh, nn.Sigmoid, nn.ELU, nn.Softplus, nn.SELU, nn.Hardtanh, nn.ReLU6]


def corners(box, n, generator):
    low, high = box
    pick = th.randint(0, 2, (n, *low.shape), generator=generator).bool()
    return th.where(pick, high, low)


# ----------------------------------------------------------------------------- the relaxations
@settings(max_examples=examples(40), deadline=None)
@given(activation=st.sampled_from([*ACTIVATIONS, nn.Identity, nn.Hardsigmoid, nn.CELU]),
       ends=st.lists(st.floats(-8, 8), min_size=2, max_size=2), seed=st.integers(0, 1000))  # fmt: skip
def test_every_relaxation_encloses_its_activation(activation, ends, seed):
    lower, upper = th.tensor([min(ends)], dtype=th.float64), th.tensor([max(ends)], dtype=th.float64)
    module = activation(negative_slope=0.3) if activation is nn.LeakyReLU else activation()
    relaxation = relax(module, lower, upper)
    z = lower + (upper - lower) * th.rand(200, 1, generator=th.Generator().manual_seed(seed), dtype=th.float64)
    z = th.cat([z, lower.view(1, 1), upper.view(1, 1)])
    values = module(z)
    intercepts = (relaxation.lower_intercept, relaxation.upper_intercept)
    lower_intercept, upper_intercept = (0.0 if b is None else b for b in intercepts)  # None: 0
    assert (relaxation.lower_slope * z + lower_intercept <= values + 1e-9).all()
    assert (values <= relaxation.upper_slope * z + upper_intercept + 1e-9).all()


# ----------------------------------------------------------------------------- soundness on the networks
@settings(max_examples=examples(25), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    residual=st.booleans(), shared_trunk=st.booleans(), aggregation=st.sampled_from(["mean", "max"]),
    activation=st.sampled_from(ACTIVATIONS), net_arch=st.sampled_from([[16, 16], [8, 12, 8], [6], []]),
    rule=st.sampled_from(RULES), epsilon=st.floats(0.0, 0.5), method=st.sampled_from(["crown", "crown-ibp"]),
    restricted=st.booleans(), seed=st.integers(0, 1000),
)  # fmt: skip
def test_safedqn_crown_bounds_contain_every_point_and_corner(residual, shared_trunk, aggregation, activation, net_arch,
                                                             rule, epsilon, method, restricted, seed):  # fmt: skip
    model = safe_model(rule, seed, residual=residual, shared_trunk=shared_trunk, dueling_aggregation=aggregation,
                       activation_fn=activation, net_arch=net_arch)  # fmt: skip
    generator = th.Generator().manual_seed(seed)
    box = observation_box(th.rand((6, OBS_DIM), generator=generator), epsilon, th.zeros(OBS_DIM), th.ones(OBS_DIM))
    network = NetworkBounds(model.q_net)
    chosen = th.randint(0, N_ACTIONS, (6,), generator=generator) if restricted else None
    pairs = network.pair_bounds(*box, method=method, chosen=chosen)
    q = network.q_bounds(*box, method=method)
    margins = margin_bounds(model.q_net.threshold, pairs)
    with th.no_grad():
        for points in [*uniform_in(box, 30, generator), *corners(box, 30, generator)]:
            values = model.q_net.q_values(points)
            total = values.q_goal + values.q_safety
            for name, head in (("goal", values.q_goal), ("safety", values.q_safety), ("total", total)):
                assert q[name].contains(head, 1e-5).all(), name
            assert pairs.total.contains(total[:, :, None] - total[:, None, :], 1e-5).all()
            assert pairs.safety.contains(values.q_safety[:, :, None] - values.q_safety[:, None, :], 1e-5).all()
            assert pairs.safety_value.contains(values.q_safety, 1e-5).all()
            margin = values.q_safety - model.q_net.threshold(values.q_safety).unsqueeze(-1)
            assert margins.contains(margin, 1e-5).all(), rule


@settings(max_examples=examples(15), deadline=None)
@given(activation=st.sampled_from([nn.ReLU, nn.Tanh, nn.ELU]), net_arch=st.sampled_from([[16, 16], [], [7]]),
       epsilon=st.floats(0.0, 0.5), method=st.sampled_from(["crown", "crown-ibp"]), seed=st.integers(0, 1000))  # fmt: skip
def test_dqn_crown_bounds_contain_every_point_and_corner(activation, net_arch, epsilon, method, seed):
    model = dqn_model(seed, activation_fn=activation, net_arch=net_arch)
    generator = th.Generator().manual_seed(seed)
    box = observation_box(th.rand((6, OBS_DIM), generator=generator), epsilon, th.zeros(OBS_DIM), th.ones(OBS_DIM))
    network = NetworkBounds(model.q_net)
    q, pairs = network.q_bounds(*box, method=method)["total"], network.pair_bounds(*box, method=method).total
    with th.no_grad():
        for points in [*uniform_in(box, 30, generator), *corners(box, 30, generator)]:
            values = model.q_net(points)
            assert q.contains(values, 1e-5).all()
            assert pairs.contains(values[:, :, None] - values[:, None, :], 1e-5).all()


@pytest.mark.parametrize("make", [lambda: safe_model("mean"), lambda: safe_model("margin:0.05", residual=True),
                                  lambda: safe_model(-0.02, shared_trunk=True), dqn_model],
                         ids=["mean", "margin-residual", "fixed-shared", "dqn"])  # fmt: skip
def test_crown_certified_decisions_cannot_be_flipped_by_strong_pgd(make):
    model = make()
    with th.no_grad():  # steeper random weights, so that some decisions flip within the radii below
        for parameter in model.q_net.parameters():
            parameter.mul_(2.0)
    obs = th.rand(150, OBS_DIM, generator=th.Generator().manual_seed(1))
    low, high = th.zeros(OBS_DIM), th.ones(OBS_DIM)
    for epsilon in (0.02, 0.2):
        certified = certify(model, obs.numpy(), epsilon, method="crown")
        actions, candidates = strongest_attack_points(model, obs, epsilon, low, high)
        for x in candidates:
            assert not (certified & (model.predict(x.numpy(), deterministic=True)[0] != actions)).any()
    assert certify(model, obs.numpy(), 0.02, method="crown").any()


# ----------------------------------------------------------------------------- tightness
@pytest.mark.parametrize(
    "kwargs",
    [{}, {"residual": True}, {"shared_trunk": True}, {"activation_fn": nn.Tanh}, {"net_arch": [32, 16, 8]}],
    ids=["relu", "residual", "shared", "tanh", "deep"],
)
def test_crown_is_never_looser_than_ibp_and_tighter_on_average(kwargs):
    """Never looser, layer by layer and on every decision quantity: by construction (CROWN's bounds are
    intersected with IBP's), so this checks the construction; tighter on average on these random
    networks: a measured property of the relaxations, which a broken backward pass would lose."""
    model = safe_model("mean", 3, **kwargs)
    network = NetworkBounds(model.q_net)
    box = observation_box(th.rand((20, OBS_DIM), generator=th.Generator().manual_seed(0)), 0.1, th.zeros(OBS_DIM),
                          th.ones(OBS_DIM))  # fmt: skip
    with th.no_grad():
        description = read_network(model.q_net)
        ibp_boxes = network.boxes(*box)
        for member in range(description.n_members):
            crown = member_bounds(description, member, Box.of(*box), full=True).boxes
            for ibp_box, crown_box in zip(ibp_boxes, crown, strict=True):
                assert (crown_box.lower >= ibp_box.lower[member] - 1e-6).all()
                assert (crown_box.upper <= ibp_box.upper[member] + 1e-6).all()
        ibp, crown, crown_ibp = (network.pair_bounds(*box, method=m) for m in ("ibp", "crown", "crown-ibp"))
        for name in ("total", "safety", "safety_vs_mean", "safety_value"):
            tight, loose = getattr(crown, name), getattr(ibp, name)
            assert (tight.lower >= loose.lower - 1e-6).all() and (tight.upper <= loose.upper + 1e-6).all(), name
            assert (tight.upper - tight.lower).mean() < 0.9 * (loose.upper - loose.lower).mean(), name
            mixed = getattr(crown_ibp, name)
            assert (mixed.upper - mixed.lower).mean() < (loose.upper - loose.lower).mean(), name


def test_crown_certifies_every_decision_ibp_certifies():
    """The violation is a monotone function of the pair bounds, so tighter bounds certify a superset."""
    model = safe_model("mean-margin:5%")
    obs = np.random.default_rng(0).random((300, OBS_DIM)).astype(np.float32)
    for epsilon in (0.01, 0.05, 0.1):
        by_ibp, by_crown = certify(model, obs, epsilon), certify(model, obs, epsilon, method="crown")
        assert not (by_ibp & ~by_crown).any()
    assert by_crown.sum() > by_ibp.sum()  # and, at 0.1 on this network, strictly more


def test_crown_ibp_mixture_moves_from_crown_to_ibp_with_beta():
    model = safe_model("mean")
    decision = DecisionBounds(model)
    obs = th.rand(32, OBS_DIM, generator=th.Generator().manual_seed(2))
    box = observation_box(obs, 0.1, th.zeros(OBS_DIM), th.ones(OBS_DIM))
    clean = decision.decide(obs)
    ibp = decision.violation_bound(box, clean)
    crown = decision.violation_bound(box, clean, method="crown-ibp")
    half = decision.violation_bound(box, clean, method="crown-ibp", beta=0.5)
    assert th.allclose(decision.violation_bound(box, clean, method="crown-ibp", beta=0.0), ibp)
    assert (crown <= half + 1e-6).all() and (half <= ibp + 1e-6).all() and (crown < ibp).any()


# ----------------------------------------------------------------------------- training with CROWN-IBP
def test_crown_ibp_regulariser_follows_sa_dqns_beta_schedule_and_trains(tmp_path):
    regularizer = SARegularizer(0.1, solver="crown-ibp", epsilon_schedule=(0.2, 0.6))
    assert [regularizer.beta_at(e) for e in (0.0, 0.05, 0.1)] == [1.0, 0.5, 0.0]  # SA-DQN: 1 - eps / eps_max
    assert SARegularizer(0.1, beta=(0.8, 0.5)).beta_at(0.1) == pytest.approx(0.4)
    for cls in (SafeDQN, RobustDQN):
        model = cls("MlpPolicy", SplitRewardEnv(OBS_DIM, 3), robust=regularizer, learning_starts=20, batch_size=16,
                    policy_kwargs={"net_arch": [16]}, seed=0).learn(150)  # fmt: skip
        model.save(tmp_path / "model.zip")
        assert cls.load(tmp_path / "model.zip").robust == regularizer


def test_regularising_a_fraction_of_the_batch_bounds_only_that_share():
    model = safe_model("mean")
    regularizer = SARegularizer(0.2, weight=1.0, kappa=1.0, fraction=0.25, epsilon_schedule=None)
    decision = regularizer.setup(model)
    obs = th.rand(40, OBS_DIM, generator=th.Generator().manual_seed(0))
    low, high = th.zeros(OBS_DIM), th.ones(OBS_DIM)
    th.manual_seed(5)
    partial = regularizer.batch(decision, obs, 0.2, low, high)
    th.manual_seed(5)
    rows = th.randperm(40)[:10]  # the subset the step drew
    full = SARegularizer(0.2, weight=1.0, kappa=1.0, epsilon_schedule=None)
    expected = full.loss(decision, obs[rows], decision.decide(obs[rows]), 0.2, low, high)
    assert th.allclose(partial.loss, expected) and partial.observations is obs
    with pytest.raises(ValueError, match="fraction"):
        SARegularizer(0.1, fraction=0.0)


def test_the_smoothed_ramp_is_sa_dqns():
    regularizer = SARegularizer(1.0, epsilon_schedule=(0.2, 0.6), epsilon_ramp="smoothed")
    ramp = np.linspace(0, 1, 201)
    values = np.array([regularizer.epsilon_at(1 - (0.2 + 0.4 * t)) for t in ramp])
    assert values[0] == 0.0 and values[-1] == pytest.approx(1.0) and (np.diff(values) >= 0).all()
    assert values[20] < 0.1 * 0.2  # slow at first (t^4), so below the linear ramp
    linear_part = values[50:]  # from a quarter of the ramp on: a straight line
    assert np.allclose(np.diff(linear_part, 2), 0.0, atol=1e-9)
    with pytest.raises(ValueError, match="epsilon_ramp"):
        SARegularizer(0.1, epsilon_ramp="cosine")


# ----------------------------------------------------------------------------- the defects of review
@pytest.mark.parametrize("activation, message", [(nn.ELU(alpha=-1.0), "ELU with alpha -1.0"),
                                                 (nn.CELU(alpha=-0.5), "CELU with alpha -0.5")])  # fmt: skip
def test_elu_and_celu_with_a_negative_alpha_are_refused(activation, message):
    model = dqn_model()
    model.q_net.q_net[1] = activation
    with pytest.raises(ValueError, match=message):
        NetworkBounds(model.q_net)
    safe = SafeDQN("MlpPolicy", SplitRewardEnv(), policy_kwargs={"activation_fn": nn.ELU})
    safe.q_net.trunk.activation = activation
    with pytest.raises(ValueError, match=message):
        certify(safe, np.zeros((1, 4), np.float32), 0.1)


@pytest.mark.parametrize("cls", [SafeDQN, RobustDQN])
def test_a_network_without_hidden_layers_is_bounded_and_trained(cls):
    model = cls("MlpPolicy", SplitRewardEnv(OBS_DIM, 3), policy_kwargs={"net_arch": []}, learning_starts=20, batch_size=16,
                seed=0, robust=SARegularizer(0.05, epsilon_schedule=None))  # fmt: skip
    model.learn(80)
    obs = np.random.default_rng(0).random((100, OBS_DIM)).astype(np.float32)
    for method in ("ibp", "crown"):
        certified = certify(model, obs, 0.05, method=method)
        actions, candidates = strongest_attack_points(model, th.as_tensor(obs), 0.05, th.zeros(OBS_DIM), th.ones(OBS_DIM))
        for x in candidates:
            assert not (certified & (model.predict(x.numpy(), deterministic=True)[0] != actions)).any()


def cancelling_dqn():
    """Q(0) = relu(x + M) - relu(0 x + M) - relu(x) + 0.01 = 0.01 exactly for x >= 0, Q(1) = 0, with M = 1e6.

    In float32, x + 1e6 rounds to a multiple of 1/16, so Q(0) is 0.01 +- 0.03 and action 1 wins at
    some x: the hidden units (about 1e6) cancel in the output (about 0.01).
    """
    model = DQN("MlpPolicy", SplitRewardEnv(1, 2), policy_kwargs={"net_arch": [3]}, seed=0)
    first, last = model.q_net.q_net[0], model.q_net.q_net[2]
    with th.no_grad():
        first.weight.copy_(th.tensor([[1.0], [0.0], [1.0]]))
        first.bias.copy_(th.tensor([1e6, 1e6, 0.0]))
        last.weight.copy_(th.tensor([[1.0, -1.0, -1.0], [0.0, 0.0, 0.0]]))
        last.bias.copy_(th.tensor([0.01, 0.0]))
    return model


def test_cancelling_hidden_units_cannot_round_a_certified_action_into_another():
    """CROWN bounds h1 - h3 = x + M - x exactly (IBP cannot), so in exact arithmetic the action holds over the
    whole ball by 0.01; the float32 network's own rounding flips it near x = 0.53."""
    model = cancelling_dqn()
    obs, epsilon = np.array([[0.5]], np.float32), 0.04
    ball = np.linspace(0.5 - epsilon, 0.5 + epsilon, 2001, dtype=np.float32).reshape(-1, 1)
    flipped = model.predict(ball, deterministic=True)[0] != 0
    assert flipped.any(), "the float32 network must flip inside the ball for this test to mean anything"
    decision = DecisionBounds(model)
    with th.no_grad():
        box = observation_box(th.as_tensor(obs).double(), epsilon, th.zeros(1).double(), th.ones(1).double(), widen=1e-6)
        exact = decision.violation_bound(box, decision.decide(th.as_tensor(obs)), dtype=th.float64, method="crown")
    assert exact.item() == pytest.approx(-0.01), "in exact arithmetic the decision holds, far beyond the old slack of 1e-5"
    for method in ("ibp", "crown"):
        assert not certify(model, obs, epsilon, method=method).any()
    with th.no_grad():  # the same network at a sane scale: certified
        model.q_net.q_net[0].bias.copy_(th.tensor([1.0, 1.0, 0.0]))
    assert certify(model, obs, epsilon, method="crown").all()


def steep(model, factor):
    with th.no_grad():  # large weights, so that float32 rounding is large enough to see
        for parameter in model.q_net.parameters():
            parameter.mul_(factor)
    return model


@pytest.mark.parametrize(
    "make",
    [
        lambda: steep(safe_model("mean", residual=True), 8.0),
        lambda: steep(safe_model("margin:0.05", shared_trunk=True, activation_fn=nn.Tanh), 8.0),
        lambda: steep(dqn_model(), 8.0),
        cancelling_dqn,
    ],
    ids=["residual", "shared-tanh", "dqn", "cancelling"],
)
@pytest.mark.parametrize("method", ["ibp", "crown"])
def test_rounding_aware_bounds_contain_the_float32_networks_values(make, method):
    """With ``rounding=True`` the bounds hold for the network as float32 computes it, not only for the exact one
    (every point sampled, the box's centres included); the exact bounds of a box of width 0 are exceeded by the
    float32 values where rounding is large (the cancelling network), which the rounding-aware ones cover."""
    model = make()
    network = NetworkBounds(model.q_net)
    dim = model.observation_space.shape[0]
    obs = th.rand(50, dim, generator=th.Generator().manual_seed(0))
    if make is cancelling_dqn:
        obs = 0.5 + 0.05 * obs  # around x = 0.53, where x + 1e6 rounds by up to 1/32
    box = observation_box(obs, 0.02, th.zeros(dim), th.ones(dim))
    bounds = network.q_bounds(box.lower.double(), box.upper.double(), th.float64, method, rounding=True)
    names = ("goal", "safety") if isinstance(model, SafeDQN) else ("total",)

    def float32_values(points):
        with th.no_grad():
            if isinstance(model, SafeDQN):
                values = model.q_net.q_values(points)
                return {"goal": values.q_goal, "safety": values.q_safety}
            return {"total": model.q_net(points)}

    for points in [obs, *uniform_in(box, 20, th.Generator().manual_seed(1))]:
        values = float32_values(points)
        for name in names:
            assert bounds[name].contains(values[name].double(), 1e-12).all(), name
    if make is cancelling_dqn:
        exact = network.q_bounds(obs.double(), obs.double(), th.float64)["total"]
        aware = network.q_bounds(obs.double(), obs.double(), th.float64, rounding=True)["total"]
        values = float32_values(obs)["total"].double()
        assert not exact.contains(values, 1e-6).all() and aware.contains(values, 1e-12).all()
