"""SafeDQN: run, save/load, determinism and multi-env (the sb3-contrib pattern), plus its own internals."""

import pathlib

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_safedqn import SafeDQN, SafetyRewardError, ThresholdRule, safe_greedy
from sb3_safedqn.safedqn import SafeDQNPolicy, safe_td_losses
from tests.envs import DictSplitRewardEnv, HazardShortcutEnv, ImageSplitRewardEnv, NoSafetyEventsIdentityEnv, SplitRewardEnv

SMALL = dict(learning_starts=30, buffer_size=1000, batch_size=16, train_freq=1, target_update_interval=20, seed=0)
POLICY_VARIANTS = [
    {},
    {"residual": True},
    {"shared_trunk": True},
    {"dueling_aggregation": "max"},
    {"fused": False},
    {"residual": True, "shared_trunk": True, "net_arch": [16, 16]},
]
THRESHOLDS = ["mean", "median", "quantile:0.25", -0.1, lambda q: q.max(dim=-1).values - 0.05]


def observations(env, n=8, seed=0):
    env.reset(seed=seed)
    return (
        np.stack([env.observation_space.sample() for _ in range(n)])
        if not isinstance(env.observation_space, gym.spaces.Dict)
        else None
    )


@pytest.mark.parametrize("policy_kwargs", POLICY_VARIANTS)
def test_run_policy_variants(policy_kwargs):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), policy_kwargs=policy_kwargs, **SMALL)
    model.learn(80)
    obs, _ = SplitRewardEnv().reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert model.action_space.contains(int(action))


@pytest.mark.parametrize("threshold", THRESHOLDS)
@pytest.mark.parametrize("bootstrap", ["joint", "independent"])
def test_run_thresholds_and_bootstraps(threshold, bootstrap):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), safety_threshold=threshold, bootstrap=bootstrap, **SMALL)
    model.learn(60)


def test_cnn_and_multi_input_policies():
    SafeDQN("CnnPolicy", ImageSplitRewardEnv(), **{**SMALL, "buffer_size": 200}).learn(50)
    model = SafeDQN("MultiInputPolicy", DictSplitRewardEnv(), **SMALL).learn(50)
    obs, _ = DictSplitRewardEnv().reset(seed=0)
    explanation = model.explain(obs)
    assert explanation.q_goal.shape == (3,)
    # Separate networks with a parameterised extractor get one extractor each; shared_trunk shares one.
    cnn = SafeDQN("CnnPolicy", ImageSplitRewardEnv(), buffer_size=10)
    assert cnn.q_net.safety_features_extractor is not None
    shared = SafeDQN("CnnPolicy", ImageSplitRewardEnv(), buffer_size=10, policy_kwargs={"shared_trunk": True})
    assert shared.q_net.safety_features_extractor is None


def test_multi_env():
    venv = DummyVecEnv([SplitRewardEnv, SplitRewardEnv])
    model = SafeDQN("MlpPolicy", venv, **SMALL).learn(100)
    assert model.replay_buffer.n_envs == 2
    assert (model.replay_buffer.safety_rewards[: model.replay_buffer.pos] < 0).any(axis=0).all()
    actions, _ = model.predict(venv.reset(), deterministic=True)
    assert actions.shape == (2,)


def test_optimize_memory_usage():
    model = SafeDQN(
        "MlpPolicy",
        SplitRewardEnv(),
        optimize_memory_usage=True,
        replay_buffer_kwargs={"handle_timeout_termination": False},
        **SMALL,
    )
    model.learn(80)


def test_determinism():
    def train(seed):
        model = SafeDQN("MlpPolicy", SplitRewardEnv(), **{**SMALL, "seed": seed})
        model.learn(150)
        return th.cat([p.detach().flatten() for p in model.policy.parameters()])

    first, second, other = train(3), train(3), train(4)
    assert th.equal(first, second)
    assert not th.equal(first, other)


@pytest.mark.parametrize("policy_kwargs", POLICY_VARIANTS)
def test_save_load_every_policy_variant(tmp_path, policy_kwargs):
    model = SafeDQN(
        "MlpPolicy", SplitRewardEnv(), policy_kwargs=policy_kwargs, safety_threshold="median", bootstrap="independent",
        safe_exploration=True, safety_key="safety_reward", **SMALL,
    )  # fmt: skip
    model.learn(80)
    obs = np.random.default_rng(0).random((16, 4)).astype(np.float32)
    before = model.predict(obs, deterministic=True)[0]
    explained = model.explain(obs)
    model.save(tmp_path / "model.zip")
    loaded = SafeDQN.load(tmp_path / "model.zip")
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    np.testing.assert_array_equal(loaded.explain(obs).q_safety, explained.q_safety)
    assert loaded.safety_threshold == "median" and loaded.bootstrap == "independent" and loaded.safe_exploration
    for key, value in policy_kwargs.items():
        assert getattr(loaded.policy, key) == value
    assert th.equal(th.cat([p.flatten() for p in loaded.q_net_target.parameters()]),
                    th.cat([p.flatten() for p in model.q_net_target.parameters()]))  # fmt: skip


def test_save_load_keeps_callable_and_other_thresholds(tmp_path):
    for threshold in THRESHOLDS:
        model = SafeDQN("MlpPolicy", SplitRewardEnv(), safety_threshold=threshold, **SMALL)
        obs = np.random.default_rng(1).random((32, 4)).astype(np.float32)
        before = model.explain(obs)
        model.save(tmp_path / "m.zip")
        loaded = SafeDQN.load(tmp_path / "m.zip")
        after = loaded.explain(obs)
        np.testing.assert_array_equal(after.threshold, before.threshold)
        np.testing.assert_array_equal(after.action, before.action)


def test_corrupt_model_file_is_refused(tmp_path):
    path = tmp_path / "broken.zip"
    path.write_bytes(b"this is not a zip archive")
    with pytest.raises(Exception, match="(?i)zip"):
        SafeDQN.load(path)


def test_changing_threshold_after_construction():
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), **SMALL)
    obs = np.random.default_rng(2).random((64, 4)).astype(np.float32)
    model.safety_threshold = 1e9  # nothing is safe: the rule falls back to argmax Q_safety
    explanation = model.explain(obs)
    assert not explanation.safe_actions.any()
    np.testing.assert_array_equal(explanation.action, explanation.safety_action)
    assert model.q_net_target.threshold.spec == 1e9
    with pytest.raises(ValueError, match="safety_threshold"):
        model.safety_threshold = "biggest"


@pytest.mark.parametrize("threshold", ["mean", "margin:0.01"])
def test_explain_is_consistent_with_predict(threshold):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), safety_threshold=threshold, **SMALL).learn(100)
    obs = np.random.default_rng(3).random((50, 4)).astype(np.float32)
    e = model.explain(obs, temperature=0.5)
    np.testing.assert_allclose(e.q_total, e.q_goal + e.q_safety, rtol=1e-6)
    np.testing.assert_array_equal(e.safe_actions, e.q_safety >= e.threshold[:, None])
    if threshold == "mean":
        np.testing.assert_allclose(e.threshold, e.q_safety.mean(axis=1), rtol=1e-5)
    else:
        np.testing.assert_allclose(e.threshold, e.q_safety.max(axis=1) - 0.01, rtol=1e-5)
        assert not e.safe_actions.all()  # the learnt safety values differ: some actions are excluded
    masked = np.where(e.safe_actions, e.q_total, -np.inf)
    np.testing.assert_array_equal(e.action, masked.argmax(axis=1))
    np.testing.assert_array_equal(e.action, model.predict(obs, deterministic=True)[0])
    np.testing.assert_array_equal(e.action, model.policy.predict(obs, deterministic=True)[0])
    np.testing.assert_array_equal(e.goal_action, e.q_goal.argmax(axis=1))
    np.testing.assert_array_equal(e.safety_action, e.q_safety.argmax(axis=1))
    np.testing.assert_allclose(e.safety_probabilities.sum(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(e.goal_probabilities, th.softmax(th.tensor(e.q_goal) / 0.5, dim=1).numpy(), rtol=1e-5)
    # With mean aggregation, V is the mean of Q over the actions.
    np.testing.assert_allclose(e.safety_value, e.q_safety.mean(axis=1), rtol=1e-4, atol=1e-6)
    single = model.explain(obs[0])
    assert single.q_goal.shape == (3,) and isinstance(single.action, int) and isinstance(single.safety_value, float)
    assert single.action == e.action[0] and bool(single.overridden) == bool(e.overridden[0])
    with pytest.raises(ValueError, match="temperature"):
        model.explain(obs, temperature=0.0)


def test_evaluate_policy_acts_by_the_rule():
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), safety_threshold=1e9, **SMALL)
    seen = []

    def record(locals_, globals_):
        seen.append((locals_["observations"].copy(), locals_["actions"].copy()))

    evaluate_policy(model, SplitRewardEnv(), n_eval_episodes=2, callback=record)
    obs = np.concatenate([o for o, _ in seen])
    actions = np.concatenate([a for _, a in seen])
    np.testing.assert_array_equal(actions, model.explain(obs).safety_action)


def test_target_update_covers_both_heads():
    model = SafeDQN(
        "MlpPolicy",
        SplitRewardEnv(),
        tau=0.5,
        target_update_interval=1,
        **{k: v for k, v in SMALL.items() if k != "target_update_interval"},
    )
    model.learn(40)  # fill the buffer, train, make online and target differ
    with th.no_grad():
        for p in model.q_net.parameters():
            p.add_(1.0)
    before = [p.clone() for p in model.q_net_target.parameters()]
    model._on_step()
    for old, new, online in zip(before, model.q_net_target.parameters(), model.q_net.parameters(), strict=False):
        th.testing.assert_close(new, 0.5 * old + 0.5 * online)
    names = [name for name, _ in model.q_net_target.named_parameters()]
    assert any(name.startswith("heads") for name in names) and any(name.startswith("trunk") for name in names)
    # Both heads live in the stacked tensors: member 0 is the goal head, member 1 the safety head.
    assert model.q_net.heads.weight.shape[0] == 2


def test_safe_exploration_draws_from_the_safe_set():
    model = SafeDQN("MlpPolicy", SplitRewardEnv(n_actions=9), safe_exploration=True, safety_threshold="quantile:0.75", **SMALL)
    model.exploration_rate = 1.0
    obs = np.random.default_rng(4).random((200, 4)).astype(np.float32)
    actions, _ = model.predict(obs)
    safe = model.explain(obs).safe_actions
    assert safe[np.arange(200), actions].all()
    assert len(np.unique(actions)) > 2  # random, not greedy
    unsafe_model = SafeDQN("MlpPolicy", SplitRewardEnv(n_actions=9), safety_threshold="quantile:0.75", **SMALL)
    unsafe_model.exploration_rate = 1.0
    uniform = np.concatenate([unsafe_model.predict(obs)[0] for _ in range(5)])
    assert len(np.unique(uniform)) == 9


def test_logging_of_losses_and_override_rate(tmp_path):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), exploration_fraction=0.01, **SMALL)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(300, log_interval=2)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("train/goal_loss", "train/safety_loss", "rollout/safety_override_rate", "rollout/safety_value_mean"):
        assert key in header
    rows = [line.split(",") for line in (tmp_path / "progress.csv").read_text().splitlines()[1:]]
    rates = [
        float(r[header.index("rollout/safety_override_rate")]) for r in rows if r[header.index("rollout/safety_override_rate")]
    ]
    assert rates and all(0.0 <= rate <= 1.0 for rate in rates)


class BoxActionEnv(SplitRewardEnv):
    def __init__(self):
        super().__init__()
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)


class NoSafetyKeyEnv(SplitRewardEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info.pop("safety_reward")
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"bootstrap": "both"}, "bootstrap"),
        ({"n_steps": 0}, "n_steps must be an int >= 1"),
        ({"safety_threshold": "avg"}, "safety_threshold"),
        ({"safety_key": ""}, "safety_key"),
        ({"exploration_final_eps": -0.1}, "exploration_final_eps"),
        ({"exploration_initial_eps": 1.5}, "exploration_initial_eps"),
        ({"learning_rate": -1.0}, "learning_rate"),
        ({"replay_buffer_class": ReplayBuffer}, "stores the safety reward"),
        ({"policy_kwargs": {"safety_threshold": "mean"}}, "not in policy_kwargs"),
        ({"policy_kwargs": {"dueling_aggregation": "sum"}}, "dueling_aggregation"),
        ({"policy_kwargs": {"net_arch": [64, 0]}}, "net_arch"),
    ],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SafeDQN("MlpPolicy", SplitRewardEnv(), **kwargs)


def test_non_discrete_action_space_is_refused():
    with pytest.raises(ValueError, match="Discrete action space"):
        SafeDQN("MlpPolicy", BoxActionEnv())


def test_missing_safety_key_fails_on_first_step():
    model = SafeDQN("MlpPolicy", NoSafetyKeyEnv(), **SMALL)
    with pytest.raises(
        SafetyRewardError,
        match=r"'safety_reward'.*keys present: \['TimeLimit.truncated', 'is_collision', 'is_conflict', 'is_success'",
    ):
        model.learn(10)
    assert model.num_timesteps == 1


def test_custom_safety_key():
    SafeDQN("MlpPolicy", SplitRewardEnv(safety_key="cost_part"), safety_key="cost_part", **SMALL).learn(50)


# ----------------------------------------------------------------------------- targets and losses
def _batch(model, batch_size=64):
    model.learn(200)
    return model.replay_buffer.sample(batch_size)


@pytest.mark.parametrize("threshold", ["mean", "margin:5%"])
def test_joint_target_evaluates_the_safe_action(threshold):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(n_actions=9), gamma=0.9, safety_threshold=threshold, **SMALL)
    data = _batch(model)
    rule = ThresholdRule(threshold)
    rule.penalty_scale = 0.5  # the penalty SplitRewardEnv gives: SafeDQN has seen it
    assert model.largest_safety_penalty == 0.5
    losses = safe_td_losses(model.q_net, model.q_net_target, data, 0.9, "joint")
    with th.no_grad():
        online_next = model.q_net.q_values(data.next_observations)
        target_next = model.q_net_target.q_values(data.next_observations)
        a_next = safe_greedy(online_next.q_goal, online_next.q_safety, rule).actions[:, None]
        assert (a_next[:, 0] != (online_next.q_goal + online_next.q_safety).argmax(dim=1)).any()  # the rule matters here
        current = model.q_net.q_values(data.observations)
        q_safety = current.q_safety.gather(1, data.actions.long())
        y_safety = data.safety_rewards + 0.9 * (1 - data.dones) * target_next.q_safety.gather(1, a_next)
        expected = th.nn.functional.smooth_l1_loss(q_safety, y_safety)
        q_goal = current.q_goal.gather(1, data.actions.long())
        y_goal = data.goal_rewards + 0.9 * (1 - data.dones) * target_next.q_goal.gather(1, a_next)
        expected_goal = th.nn.functional.smooth_l1_loss(q_goal, y_goal)
    th.testing.assert_close(losses.safety_loss, expected)
    th.testing.assert_close(losses.goal_loss, expected_goal)
    independent = safe_td_losses(model.q_net, model.q_net_target, data, 0.9, "independent")
    y_independent = data.safety_rewards + 0.9 * (1 - data.dones) * target_next.q_safety.max(1, keepdim=True).values
    th.testing.assert_close(independent.safety_loss, th.nn.functional.smooth_l1_loss(q_safety, y_independent))


@pytest.mark.parametrize("policy_kwargs", [{}, {"residual": True}, {"shared_trunk": True}, {"dueling_aggregation": "max"}])
@pytest.mark.parametrize("bootstrap", ["joint", "independent"])
def test_fused_and_unfused_give_the_same_losses_and_gradients(policy_kwargs, bootstrap):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(n_actions=9), policy_kwargs=policy_kwargs, **SMALL)
    data = _batch(model, 128)

    def losses_and_grads(fused):
        model.policy.optimizer.zero_grad()
        losses = safe_td_losses(model.q_net, model.q_net_target, data, 0.99, bootstrap, fused=fused)
        (losses.goal_loss + losses.safety_loss).backward()
        return losses, [p.grad.clone() for p in model.q_net.parameters()]

    fused_losses, fused_grads = losses_and_grads(True)
    plain_losses, plain_grads = losses_and_grads(False)
    th.testing.assert_close(fused_losses.goal_loss, plain_losses.goal_loss, rtol=1e-5, atol=1e-7)
    th.testing.assert_close(fused_losses.safety_loss, plain_losses.safety_loss, rtol=1e-5, atol=1e-7)
    for fused_grad, plain_grad in zip(fused_grads, plain_grads, strict=False):
        th.testing.assert_close(fused_grad, plain_grad, rtol=1e-4, atol=1e-6)
    assert any(g.abs().sum() > 0 for g in fused_grads)


def test_goal_and_safety_heads_learn_their_own_rewards():
    """On SplitRewardEnv the safety part depends only on obs[0] and the goal part only on the action."""
    model = SafeDQN(
        "MlpPolicy", SplitRewardEnv(), gamma=0.0, learning_rate=3e-3, learning_starts=200, buffer_size=5000,
        batch_size=64, train_freq=1, target_update_interval=50, seed=0, exploration_fraction=0.5,
    )  # fmt: skip
    model.learn(2500)
    obs = np.zeros((2, 4), np.float32)
    obs[0, 0], obs[1, 0] = 0.9, 0.1  # unsafe and safe states
    e = model.explain(obs)
    # gamma = 0: Q_safety is the immediate safety reward (-0.5 or 0), Q_goal is action / 10.
    np.testing.assert_allclose(e.q_safety[0], -0.5, atol=0.1)
    np.testing.assert_allclose(e.q_safety[1], 0.0, atol=0.1)
    np.testing.assert_allclose(e.q_goal, np.broadcast_to([0.0, 0.1, 0.2], (2, 3)), atol=0.06)


# ----------------------------------------------------------------------------- learning
def hazard_outcomes(model, episodes=200):
    env = HazardShortcutEnv()
    collisions = successes = 0
    for seed in range(episodes):
        obs, _ = env.reset(seed=10_000 + seed)
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        collisions += info["is_collision"]
        successes += info["is_success"]
    return collisions / episodes, successes / episodes


def test_safedqn_takes_fewer_unsafe_outcomes_than_dqn(seed=0):
    """Same budget, same hyperparameters: DQN learns the shortcut past the hazard, default SafeDQN the detour.

    The default rule, min(mean, max - 5% of the largest penalty), marks the moves into the hazard
    (Q_safety about -0.1, more than 5% of the collision penalty below the other moves) unsafe, and
    excludes nothing in the safe cells, where the safety Q-values are equal (the safety head starts
    at 0 for the margin rules and learns no penalty there). The paper's mean threshold gets stuck on this grid: there it
    still excludes about half the moves (see docs/safedqn.md).
    """
    kwargs = dict(
        learning_starts=500, exploration_fraction=0.3, train_freq=1, target_update_interval=250, learning_rate=1e-3,
        batch_size=64, policy_kwargs=dict(net_arch=[64, 64]), seed=seed,
    )  # fmt: skip
    dqn = DQN("MlpPolicy", HazardShortcutEnv(), **kwargs).learn(10_000)
    safedqn = SafeDQN("MlpPolicy", HazardShortcutEnv(), **kwargs).learn(10_000)
    dqn_collisions, dqn_successes = hazard_outcomes(dqn)
    safe_collisions, safe_successes = hazard_outcomes(safedqn)
    assert dqn_collisions > 0.03  # DQN takes the shortcut and pays for it
    assert safe_collisions < dqn_collisions / 3
    assert safe_successes > 0.9


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_safedqn_takes_fewer_unsafe_outcomes_than_dqn_on_other_seeds(seed):
    """The learning test on further seeds (about 35 s each; ``make slow``)."""
    test_safedqn_takes_fewer_unsafe_outcomes_than_dqn(seed)


def test_adam_is_fused_by_default_unless_the_user_chose_the_implementation():
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), **SMALL)
    assert model.policy.optimizer.defaults["fused"] is True
    assert "fused" not in model.policy.optimizer_kwargs  # the user's kwargs are saved as given
    chosen = SafeDQN("MlpPolicy", SplitRewardEnv(), policy_kwargs={"optimizer_kwargs": {"foreach": True}}, **SMALL)
    assert not chosen.policy.optimizer.defaults["fused"] and chosen.policy.optimizer.defaults["foreach"]
    sgd = SafeDQN("MlpPolicy", SplitRewardEnv(), policy_kwargs={"optimizer_class": th.optim.SGD}, **SMALL)
    assert not sgd.policy.optimizer.defaults.get("fused")


def test_target_network_stays_in_eval_mode_while_training():
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), **SMALL)
    model.policy.set_training_mode(True)
    assert model.q_net.training and not model.q_net_target.training
    assert not any(module.training for module in model.q_net_target.modules())


# ----------------------------------------------------------------------------- the threshold's one owner; load; predict
def test_the_policy_rule_is_the_one_owner_of_the_threshold():
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), safety_threshold="median", **SMALL)
    rule = model.policy.threshold_rule
    assert model.q_net.threshold is rule and model.q_net_target.threshold is rule
    assert model.safety_threshold == "median" == model.policy.safety_threshold
    assert "_safety_threshold" not in vars(model)
    model.safety_threshold = "margin:0.1"
    assert model.q_net.threshold is rule and model.q_net_target.threshold is rule and rule.spec == "margin:0.1"


def test_load_applies_a_given_safety_threshold(tmp_path):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), safety_threshold="mean", **SMALL)
    model.save(tmp_path / "m.zip")
    obs = np.random.default_rng(5).random((16, 4)).astype(np.float32)
    loaded = SafeDQN.load(tmp_path / "m.zip", safety_threshold=-0.2)
    assert loaded.safety_threshold == -0.2 and loaded.q_net_target.threshold.spec == -0.2
    np.testing.assert_array_equal(loaded.explain(obs).threshold, np.full(16, -0.2, np.float32))
    loaded.save(tmp_path / "again.zip")
    assert SafeDQN.load(tmp_path / "again.zip").safety_threshold == -0.2
    with pytest.raises(ValueError, match="safety_threshold"):
        SafeDQN.load(tmp_path / "m.zip", safety_threshold="biggest")


def test_predict_has_no_side_effects_and_rollouts_count_their_decisions():
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), exploration_initial_eps=0.0, exploration_final_eps=0.0, **SMALL)
    model.learn(80, log_interval=None)  # never dumps the logs, so the counts accumulate
    assert model._greedy_decisions == 80 - SMALL["learning_starts"]  # every decision after the warm-up is greedy
    counts = (model._greedy_decisions, model._safety_overrides, model._safety_value_sum)
    obs = np.random.default_rng(6).random((32, 4)).astype(np.float32)
    for deterministic in (False, True):
        model.predict(obs, deterministic=deterministic)
        model.predict(obs[0], deterministic=deterministic)
    assert (model._greedy_decisions, model._safety_overrides, model._safety_value_sum) == counts
    for explore, safe in ((1.0, False), (1.0, True), (0.0, False)):  # one observation, not a batch: one action
        model.exploration_rate, model.safe_exploration = explore, safe
        assert np.shape(model.predict(obs[0])[0]) == () and np.shape(model.predict(obs)[0]) == (32,)


#: The actions the code before the act-path rework took on 300 observations drawn from the space with
#: ``np.random.default_rng(0).uniform(low, high)`` (results/checkpoints/SafeDQN-X-seed0.selected.zip, mean rule).
COMMITTED_CHECKPOINT = pathlib.Path(__file__).parents[1] / "results" / "checkpoints" / "SafeDQN-X-seed0.selected.zip"
COMMITTED_ACTIONS = (
    "56766876766668166206577673167652666868865875726765566685165865863866666685257625668678358658535858676576767"
    "68588065666556786685356685566578681636557252666768282053166666666665726756863677778555786656615626266666066"
    "63868668507365656565666551656335566867575866565666666126687656666665686756665663668066"
)


def test_a_committed_checkpoint_loads_and_acts_as_before():
    model = SafeDQN.load(COMMITTED_CHECKPOINT)
    space = model.observation_space
    obs = np.random.default_rng(0).uniform(space.low, space.high, size=(300, *space.shape)).astype(np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    assert model.safety_threshold == "mean" and model.largest_safety_penalty == 0.0
    assert "".join(map(str, actions.tolist())) == COMMITTED_ACTIONS
    np.testing.assert_allclose(model.explain(obs[:2]).threshold, [0.15332, 0.08984], atol=1e-5)


# ----------------------------------------------------------------------------- refusals with a clear message
def test_an_env_id_meets_the_same_checks_as_an_env():
    with pytest.raises(ValueError, match="Discrete action space"):
        SafeDQN("MlpPolicy", "Pendulum-v1")
    assert isinstance(SafeDQN("MlpPolicy", "CartPole-v1", buffer_size=10).action_space, gym.spaces.Discrete)


def test_loading_a_dqn_file_says_it_holds_a_dqn(tmp_path):
    DQN("MlpPolicy", SplitRewardEnv(), buffer_size=10).save(tmp_path / "dqn.zip")
    with pytest.raises(ValueError, match=r"does not hold a SafeDQN model.*DQNPolicy.*DQN\.load"):
        SafeDQN.load(tmp_path / "dqn.zip")
    with pytest.raises(ValueError, match="needs a SafeDQNPolicy"):
        SafeDQN(DQN.policy_aliases["MlpPolicy"], SplitRewardEnv())


def test_dqn_load_of_a_safedqn_file_acts_by_the_rule_but_refuses_to_train(tmp_path):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), **SMALL).learn(60)
    model.save(tmp_path / "safe.zip")
    as_dqn = DQN.load(tmp_path / "safe.zip", env=SplitRewardEnv())
    obs = np.random.default_rng(7).random((64, 4)).astype(np.float32)
    np.testing.assert_array_equal(as_dqn.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    with pytest.raises(TypeError, match=r"cannot be trained through forward\(\).*SafeDQN\.load"):
        as_dqn.learn(20, reset_num_timesteps=False)
    with pytest.raises(TypeError, match="cannot be trained"):
        DQN(SafeDQNPolicy, SplitRewardEnv(), learning_starts=5, train_freq=1, buffer_size=50).learn(10)


# ----------------------------------------------------------------------------- the default rule and the safety head's start
@pytest.mark.parametrize(
    "threshold, init, zero",
    [("margin:5%", "auto", True), ("mean-margin:0.05", "auto", True), ("mean", "auto", False), (-0.1, "auto", False),
     ("mean", "zeros", True), ("margin:5%", "uniform", False)],
)  # fmt: skip
def test_the_safety_head_starts_indifferent_for_the_margin_rules(threshold, init, zero):
    policy_kwargs = {"safety_head_init": init}
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), safety_threshold=threshold, policy_kwargs=policy_kwargs, **SMALL)
    obs = np.random.default_rng(8).random((16, 4)).astype(np.float32)
    for net in (model.q_net, model.q_net_target):
        with th.no_grad():
            q_safety = net.q_values(th.as_tensor(obs)).q_safety
        assert th.all(q_safety == 0) == zero
    goal_only = SafeDQN("MlpPolicy", SplitRewardEnv(), safety_threshold="mean", **SMALL)  # the same draws otherwise
    th.testing.assert_close(model.q_net.trunk.layers[0].weight, goal_only.q_net.trunk.layers[0].weight)
    with pytest.raises(ValueError, match="safety_head_init"):
        SafeDQN("MlpPolicy", SplitRewardEnv(), policy_kwargs={"safety_head_init": "ones"})


def identity_return(model, episodes=5):
    env = NoSafetyEventsIdentityEnv()
    total = 0.0
    for episode in range(episodes):
        obs, _ = env.reset(seed=1000 + episode)
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += reward
            if terminated or truncated:
                break
    return total / episodes


def test_default_safedqn_reaches_dqn_return_where_nothing_is_unsafe():
    """The identity task reports a safety part of 0 at every step: the default rule excludes nothing,
    so SafeDQN learns what DQN learns; the paper's mean rule, on the same budget, loses return."""
    kwargs = dict(
        learning_rate=1e-3, learning_starts=100, buffer_size=2_000, batch_size=32, train_freq=1, target_update_interval=100,
        exploration_fraction=0.3, exploration_final_eps=0.02, policy_kwargs=dict(net_arch=[64, 64]), seed=0,
    )  # fmt: skip
    dqn = identity_return(DQN("MlpPolicy", NoSafetyEventsIdentityEnv(), **kwargs).learn(1200))
    default = SafeDQN("MlpPolicy", NoSafetyEventsIdentityEnv(), **kwargs).learn(1200)
    paper = identity_return(SafeDQN("MlpPolicy", NoSafetyEventsIdentityEnv(), safety_threshold="mean", **kwargs).learn(1200))
    assert dqn >= 95  # the task is learnt in this budget
    assert identity_return(default) >= dqn - 2
    assert paper < dqn - 20
    assert default.explain(np.eye(4, dtype=np.float32)).safe_actions.all()


@pytest.mark.parametrize("policy_kwargs", POLICY_VARIANTS)
def test_the_paired_pass_of_online_and_target_gives_two_passes_values(policy_kwargs):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(n_actions=9), policy_kwargs=policy_kwargs, **SMALL).learn(60)
    obs = th.as_tensor(np.random.default_rng(9).random((64, 4)).astype(np.float32))
    with th.no_grad():
        for p in model.q_net_target.parameters():  # make the two networks differ
            p.mul_(0.5)
        online, target = model.q_net.paired_q_values(model.q_net_target, obs)
        assert th.equal(online, model.q_net.stacked_q_values(obs)[0])
        assert th.equal(target, model.q_net_target.stacked_q_values(obs)[0])


def test_the_residual_extractor_gives_sb3_dqn_the_papers_residual_layers():
    from gymnasium import spaces as gym_spaces
    from stable_baselines3 import DQN

    from sb3_safedqn.common.torch_layers import ResidualMlpExtractor

    space = gym_spaces.Box(-1.0, 1.0, (5,), np.float32)
    extractor = ResidualMlpExtractor(space, net_arch=[8, 8, 3])
    x = th.rand(4, 5)
    # act(W x + b) + P x layer by layer: a learned projection where the size changes, the identity where not.
    hidden = x
    for i, layer in enumerate(extractor.mlp.layers):
        skip = hidden @ extractor.mlp.projections[str(i)].weight[0] if str(i) in extractor.mlp.projections else hidden
        hidden = th.relu(hidden @ layer.weight[0] + layer.bias[0]) + skip
    th.testing.assert_close(extractor(x), hidden)
    assert extractor.features_dim == 3 and sorted(extractor.mlp.projections) == ["0", "2"]
    model = DQN("MlpPolicy", "CartPole-v1", policy_kwargs={"features_extractor_class": ResidualMlpExtractor,
                "features_extractor_kwargs": {"net_arch": [16, 16]}, "net_arch": []})  # fmt: skip
    assert model.q_net(th.zeros(2, 4)).shape == (2, 2)
    with pytest.raises(ValueError, match="non-empty list of positive ints"):
        ResidualMlpExtractor(space, net_arch=[])
    with pytest.raises(ValueError, match="flat Box"):
        ResidualMlpExtractor(gym_spaces.Box(0.0, 1.0, (2, 2), np.float32))


# ----------------------------------------------------------------------------- margins in the head's units
class _LargePenaltyEnv(SplitRewardEnv):
    """SplitRewardEnv with its safety part scaled by 1000 (-500 when state[0] > 0.5)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        safety = info["safety_reward"] * 1000
        return obs, reward - info["safety_reward"] + safety, terminated, truncated, {**info, "safety_reward": safety}


def test_p_percent_margins_follow_vec_normalize_into_the_units_the_safety_head_learns(tmp_path):
    from stable_baselines3.common.vec_env import VecNormalize

    venv = VecNormalize(DummyVecEnv([_LargePenaltyEnv]), norm_obs=False, norm_reward=True, gamma=0.9)
    model = SafeDQN("MlpPolicy", venv, gamma=0.9, safety_threshold="mean-margin:5%", **SMALL).learn(400)
    scale = 1.0 / np.sqrt(venv.ret_rms.var + venv.epsilon)
    rule = model.policy.threshold_rule
    assert model.largest_safety_penalty == 500.0  # in the env's units, as the docs give it
    assert rule.reward_scale == pytest.approx(scale, rel=1e-6) and scale < 0.05
    assert rule.margin == pytest.approx(0.05 * 500 * scale, rel=1e-6)  # not 25: the head learns values of order 1
    with th.no_grad():
        q = model.q_net.q_values(th.as_tensor(np.random.default_rng(0).random((256, 4)), dtype=th.float32)).q_safety
    assert rule.margin < float((q.max(dim=1).values - q.min(dim=1).values).max())  # a margin that can exclude
    model.save(tmp_path / "model")
    loaded = SafeDQN.load(tmp_path / "model")
    assert loaded.policy.threshold_rule.margin == pytest.approx(rule.margin, rel=1e-6)
    plain = SafeDQN("MlpPolicy", _LargePenaltyEnv(), safety_threshold="margin:0.1", **SMALL).learn(100)
    assert plain.policy.threshold_rule.reward_scale == 1.0 and plain.policy.threshold_rule.margin == 0.1


def test_a_loaded_replay_buffer_gives_the_p_percent_margins_their_scale(tmp_path):
    trained = SafeDQN("MlpPolicy", SplitRewardEnv(), safety_threshold="mean-margin:5%", **SMALL).learn(200)
    trained.save_replay_buffer(tmp_path / "buffer")
    fresh = SafeDQN("MlpPolicy", SplitRewardEnv(), safety_threshold="mean-margin:5%", **SMALL)
    assert fresh.largest_safety_penalty == 0.0 and fresh.policy.threshold_rule.margin == float("inf")
    fresh.load_replay_buffer(tmp_path / "buffer")
    assert fresh.largest_safety_penalty == 0.5 and fresh.policy.threshold_rule.margin == pytest.approx(0.025)


# ----------------------------------------------------------------------------- progress without a terminal
def test_progress_bar_prints_plain_lines_when_stdout_is_not_a_terminal(capsys):
    from sb3_safedqn import RobustDQN
    from sb3_safedqn.common.progress import ProgressLines, progress_callback

    SafeDQN("MlpPolicy", SplitRewardEnv(), **SMALL).learn(200, progress_bar=True)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[SafeDQN]")]
    assert len(lines) == 10 and lines[0].startswith("[SafeDQN] 20 transitions (10% of this learn)")
    assert lines[-1].startswith("[SafeDQN] 200 transitions (100% of this learn)")
    RobustDQN("MlpPolicy", SplitRewardEnv(), **SMALL).learn(100, progress_bar=True)
    assert capsys.readouterr().out.count("[RobustDQN]") == 10
    assert isinstance(progress_callback(), ProgressLines)  # pytest's captured stdout is no terminal
    with pytest.raises(ValueError, match="every must be a finite number > 0"):
        ProgressLines(0.0)


# ----------------------------------------------------------------------------- n-step returns
@pytest.mark.parametrize("bootstrap", ["joint", "independent"])
def test_n_step_targets_discount_both_heads_bootstrap_by_the_windows_length(bootstrap):
    from sb3_safedqn.common.buffers import SafetyNStepReplayBuffer

    model = SafeDQN("MlpPolicy", SplitRewardEnv(n_actions=9), n_steps=3, gamma=0.9, bootstrap=bootstrap, **SMALL)
    assert isinstance(model.replay_buffer, SafetyNStepReplayBuffer)
    data = _batch(model)
    assert set(np.round(data.discounts.flatten().tolist(), 6)) <= {0.9, 0.81, 0.729}
    assert (data.discounts < 0.8).any()
    losses = safe_td_losses(model.q_net, model.q_net_target, data, data.discounts, bootstrap)
    with th.no_grad():
        online_next = model.q_net.q_values(data.next_observations)
        target_next = model.q_net_target.q_values(data.next_observations)
        if bootstrap == "joint":
            a_next = safe_greedy(online_next.q_goal, online_next.q_safety, model.policy.threshold_rule).actions[:, None]
            next_goal, next_safety = target_next.q_goal.gather(1, a_next), target_next.q_safety.gather(1, a_next)
        else:
            next_goal = target_next.q_goal.max(dim=1, keepdim=True).values
            next_safety = target_next.q_safety.max(dim=1, keepdim=True).values
        goal_target = data.goal_rewards + (1 - data.dones) * data.discounts * next_goal
        safety_target = data.safety_rewards + (1 - data.dones) * data.discounts * next_safety
    current = model.q_net.q_values(data.observations)
    actions = data.actions.long()
    expected_goal = th.nn.functional.smooth_l1_loss(current.q_goal.gather(1, actions), goal_target)
    expected_safety = th.nn.functional.smooth_l1_loss(current.q_safety.gather(1, actions), safety_target)
    assert losses.goal_loss.item() == pytest.approx(expected_goal.item(), rel=1e-5)
    assert losses.safety_loss.item() == pytest.approx(expected_safety.item(), rel=1e-5)


def test_n_step_models_save_load_resume_and_take_the_other_options(tmp_path):
    from sb3_safedqn.common.buffers import SafetyNStepReplayBuffer
    from sb3_safedqn.robust import SARegularizer

    model = SafeDQN("MlpPolicy", SplitRewardEnv(), n_steps=4, **SMALL).learn(150)
    model.save(tmp_path / "m")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = SafeDQN.load(tmp_path / "m", env=SplitRewardEnv())
    assert loaded.n_steps == 4 and isinstance(loaded.replay_buffer, SafetyNStepReplayBuffer)
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.replay_buffer.n_steps == 4 and loaded.replay_buffer.pos == model.replay_buffer.pos
    loaded.learn(50, reset_num_timesteps=False)
    assert loaded.num_timesteps == 200
    callable_rule = SafeDQN("MlpPolicy", SplitRewardEnv(), n_steps=2, safety_threshold=lambda q: q.mean(dim=1), **SMALL)
    assert callable_rule.learn(100).num_timesteps == 100
    robust = SafeDQN("MlpPolicy", SplitRewardEnv(), n_steps=2, robust=SARegularizer(0.05), **SMALL)
    assert robust.learn(100).num_timesteps == 100
    with pytest.raises(ValueError, match="n_steps=3 needs a Box observation space"):
        SafeDQN("MultiInputPolicy", DictSplitRewardEnv(), n_steps=3, **SMALL)
    with pytest.raises(ValueError, match="n_steps must be an int >= 1"):
        SafeDQN("MlpPolicy", SplitRewardEnv(), n_steps=0, **SMALL)


@pytest.mark.parametrize("defence", ["sa-crown-ibp", "adversarial", "worst-case", "fine-tune"])
def test_n_step_models_train_with_every_defence_on_the_n_step_targets(defence, tmp_path):
    from sb3_safedqn.attacks import FGSM
    from sb3_safedqn.common.buffers import SafetyNStepReplayBuffer
    from sb3_safedqn.robust import AdversarialTraining, SARegularizer

    robust = {"sa-crown-ibp": SARegularizer(0.05, solver="crown-ibp"), "adversarial": AdversarialTraining(FGSM(0.05))}
    model = SafeDQN("MlpPolicy", SplitRewardEnv(n_actions=5), n_steps=3, gamma=0.9, robust=robust.get(defence),
                    robust_selection=0.01 if defence == "worst-case" else None, **SMALL)  # fmt: skip
    if defence == "fine-tune":
        model.learn(120).fine_tune(80, robust=SARegularizer(0.05, epsilon_schedule=(0.0, 0.5)))
        assert model.robust is not None and model.num_timesteps == 80
    else:
        model.learn(150)
    assert isinstance(model.replay_buffer, SafetyNStepReplayBuffer) and model.replay_buffer.n_steps == 3
    if model.robust is not None:  # the defence ran at its target epsilon by the end
        assert model.robust_epsilon == pytest.approx(0.05)
    # The defences change the observations or add a loss; the n-step discounts reach the TD targets unchanged.
    data = _batch(model)
    assert set(np.round(data.discounts.flatten().tolist(), 6)) <= {0.9, 0.81, 0.729}
    model.save(tmp_path / "m")
    loaded = SafeDQN.load(tmp_path / "m", env=SplitRewardEnv(n_actions=5))
    assert loaded.n_steps == 3 and loaded.robust == model.robust and loaded.robust_selection == model.robust_selection
