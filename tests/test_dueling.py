"""The dueling combination and the dueling Q-network for SB3's DQN (sb3_safedqn.common.dueling)."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN

from sb3_safedqn import DuelingDQNPolicy
from sb3_safedqn.common.dueling import DuelingHead, DuelingQNetwork, dueling_combine
from sb3_safedqn.common.torch_layers import ResidualMlpExtractor


def test_dueling_combine_centres_each_samples_own_advantages():
    out = th.tensor([[1.0, 0.0, 2.0, 4.0], [-1.0, 10.0, 10.0, 40.0]])
    q, value = dueling_combine(out, "mean")
    assert th.equal(value, th.tensor([1.0, -1.0]))
    assert th.allclose(q, th.tensor([[-1.0, 1.0, 3.0], [-11.0, -11.0, 19.0]]))
    assert th.allclose(q.mean(dim=1), value)  # the mean baseline makes V the mean Q
    # Per sample: a sample's Q-values do not depend on the rest of its batch (the reference's batch-wide mean).
    assert th.equal(dueling_combine(out[:1], "mean")[0], q[:1])
    q_max, _ = dueling_combine(out, "max")
    assert th.allclose(q_max.max(dim=1).values, value)


def test_a_dqn_with_the_dueling_policy_has_a_dueling_head_that_trains_saves_and_loads(tmp_path):
    model = DQN(DuelingDQNPolicy, "CartPole-v1", policy_kwargs={"net_arch": [32, 16]}, learning_starts=500,
                target_update_interval=250, exploration_fraction=0.3, seed=3, device="cpu")  # fmt: skip
    for network in (model.q_net, model.q_net_target):
        assert isinstance(network, DuelingQNetwork) and isinstance(network.q_net, DuelingHead)
        assert [m.out_features for m in network.q_net.trunk if isinstance(m, th.nn.Linear)] == [32, 16]
        assert network.q_net.value_and_advantage.out_features == 1 + 2
    obs = th.as_tensor(np.random.default_rng(0).normal(size=(5, 4)), dtype=th.float32)
    with th.no_grad():
        q = model.q_net(obs)
        assert th.allclose(q.mean(dim=1), model.q_net.state_values(obs), atol=1e-6)
    model.learn(8_000)
    with th.no_grad():
        assert not th.allclose(model.q_net(obs), q)  # the dueling head is what trains
    path = tmp_path / "dueling.zip"
    model.save(path)
    loaded = DQN.load(path, device="cpu")
    assert isinstance(loaded.policy, DuelingDQNPolicy) and loaded.policy.dueling_aggregation == "mean"
    with th.no_grad():
        assert th.equal(loaded.q_net(obs), model.q_net(obs))


def test_the_dueling_policy_keeps_its_aggregation_and_takes_a_features_extractor(tmp_path):
    model = DQN(DuelingDQNPolicy, "CartPole-v1", seed=0, device="cpu", policy_kwargs={
        "dueling_aggregation": "max", "net_arch": [], "features_extractor_class": ResidualMlpExtractor,
        "features_extractor_kwargs": {"net_arch": [16, 8]}})  # fmt: skip
    assert model.q_net.dueling_aggregation == model.q_net_target.dueling_aggregation == "max"
    assert model.q_net.q_net.value_and_advantage.in_features == 8
    assert model.q_net.features_extractor is not model.q_net_target.features_extractor
    obs = th.zeros((2, 4))
    with th.no_grad():
        assert th.allclose(model.q_net(obs).max(dim=1).values, model.q_net.state_values(obs))
    model.save(tmp_path / "max.zip")
    assert DQN.load(tmp_path / "max.zip", device="cpu").policy.dueling_aggregation == "max"


@pytest.mark.parametrize("aggregation", ["sum", None, 1])
def test_an_unknown_dueling_aggregation_is_refused(aggregation):
    with pytest.raises(ValueError, match=r"dueling_aggregation must be one of \('mean', 'max'\), got"):
        DQN(DuelingDQNPolicy, "CartPole-v1", device="cpu", policy_kwargs={"dueling_aggregation": aggregation})


def test_certification_refuses_the_dueling_dqn_by_name():
    from sb3_safedqn.robust.bounds import NetworkBounds

    model = DQN(DuelingDQNPolicy, "CartPole-v1", device="cpu")
    with pytest.raises(ValueError, match="do not cover DuelingDQNPolicy's dueling head"):
        NetworkBounds(model.q_net)
