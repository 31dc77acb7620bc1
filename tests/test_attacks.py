"""Observation attacks: bounds, timing, targets, no parameter gradients, every supported model class."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st
from sb3_contrib import QRDQN, TRPO, MaskablePPO, RecurrentPPO
from stable_baselines3 import A2C, DQN, PPO, SAC
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper, VecFrameStack, VecNormalize

from sb3_safedqn import DuelingDQNPolicy, SafeDQN
from sb3_safedqn.attacks import FGSM, PGD, StrategicallyTimed, Uniform, VecAttack, action_preference, register_scores
from tests.envs import SplitRewardEnv
from tests.profiles import examples


class MixedBoundsEnv(SplitRewardEnv):
    """Features with finite, half-infinite and infinite bounds."""

    def __init__(self):
        super().__init__(obs_dim=4, n_actions=3)
        self.observation_space = spaces.Box(
            np.array([0.0, -1.0, -np.inf, -np.inf], np.float32), np.array([1.0, 1.0, 5.0, np.inf], np.float32)
        )

    def _observe(self, state):
        return np.array([state[0], 2 * state[1] - 1, 10 * state[2] - 5, 100 * state[3]], np.float32)


class SignEnv(gym.Env):
    """x ~ U[-1, 1]; reward 1 for action 0 when x > 0 or action 1 when x < 0. Episodes of 20 steps."""

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.x = self.np_random.uniform(-1, 1, size=1).astype(np.float32)
        return self.x.copy(), {}

    def step(self, action):
        reward = float((self.x[0] > 0) == (int(action) == 0))
        self.t += 1
        self.x = self.np_random.uniform(-1, 1, size=1).astype(np.float32)
        return self.x.copy(), reward, False, self.t >= 20, {"safety_reward": 0.0}


def sign_dqn():
    """A DQN whose Q-values are exactly (x, -x): its action is 0 for x > 0, 1 for x < 0."""
    model = DQN("MlpPolicy", SignEnv(), policy_kwargs={"net_arch": []}, learning_starts=0, buffer_size=10)
    with th.no_grad():
        linear = model.q_net.q_net[0]
        linear.weight.copy_(th.tensor([[1.0], [-1.0]]))
        linear.bias.zero_()
    return model


def vec(env_class, n=2, seed=0):
    venv = DummyVecEnv([env_class] * n)
    venv.seed(seed)
    return venv


def no_param_grads(model):
    return all(p.grad is None for p in model.policy.parameters())


@pytest.mark.parametrize("perturbation", [FGSM(0.3), PGD(0.3, steps=5), PGD(0.3, steps=3, random_start=False, targeted=True)])
def test_linf_bound_and_feature_wise_clipping(perturbation):
    model = DQN("MlpPolicy", MixedBoundsEnv(), buffer_size=10)
    env = VecAttack(vec(MixedBoundsEnv, n=3), model, perturbation, seed=0)
    space = env.observation_space
    clean = np.stack([space.sample() for _ in range(500)])
    clean[:100, 0] = 0.0  # on the lower bound
    clean[100:200, 1] = 1.0  # on the upper bound
    adversarial, attacked, _ = env.attack(clean)
    assert attacked.all() and adversarial.dtype == clean.dtype
    assert np.abs(adversarial - clean).max() <= 0.3 + 1e-6
    assert (adversarial >= space.low).all() and (adversarial <= space.high).all()
    assert (np.abs(adversarial - clean) > 0.29).mean() > 0.5  # the budget is used where the bounds allow it
    assert no_param_grads(model)


def test_step_and_reset_observations_are_perturbed_env_state_is_not():
    model = DQN("MlpPolicy", MixedBoundsEnv(), buffer_size=10)
    inner = vec(MixedBoundsEnv, n=2)
    env = VecAttack(inner, model, FGSM(0.2))
    obs = env.reset()
    clean = np.stack([e._observe(e.state) for e in inner.envs])
    assert np.abs(obs - clean).max() == pytest.approx(0.2, abs=1e-6)
    for _ in range(12):
        obs, _, dones, infos = env.step(np.zeros(2, dtype=int))
        clean = np.stack([e._observe(e.state) for e in inner.envs])
        assert 0 < np.abs(obs - clean).max() <= 0.2 + 1e-6
        assert infos[0]["attack"]["attacked"] and 0 <= infos[0]["attack"]["preference"] <= 1
        if dones.any():
            terminal = infos[int(np.flatnonzero(dones)[0])]["terminal_observation"]
            assert terminal.shape == (4,)
    assert env.stats.decisions == 24 and env.stats.attacks == 24 and env.stats.frequency == 1.0
    assert env.stats.episode_decisions == [10, 10]


class KeepCleanTerminals(VecEnvWrapper):
    """Records copies of the clean terminal observations before the attack above it perturbs them."""

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.clean_terminals = {i: infos[i]["terminal_observation"].copy() for i in np.flatnonzero(dones)}
        return obs, rewards, dones, infos


def test_terminal_observations_are_perturbed_in_the_same_batch():
    model = DQN("MlpPolicy", MixedBoundsEnv(), buffer_size=10)
    recorder = KeepCleanTerminals(vec(MixedBoundsEnv, n=2))
    env = VecAttack(recorder, model, FGSM(0.2))
    obs, finished = env.reset(), 0
    for _ in range(10):
        obs, _, dones, infos = env.step(np.zeros(2, dtype=int))
        for i, clean in recorder.clean_terminals.items():
            difference = np.abs(infos[i]["terminal_observation"] - clean)
            assert 0 < difference.max() <= 0.2 + 1e-6
            finished += 1
    assert finished == 2 and env.stats.decisions == 20  # terminal observations are not decisions


@pytest.mark.parametrize("indices", [[1, 3], np.array([False, True, False, True])])
def test_an_attack_on_chosen_rows_leaves_the_others_clean(indices):
    model = DQN("MlpPolicy", MixedBoundsEnv(), buffer_size=10)
    recorder = KeepCleanTerminals(vec(MixedBoundsEnv, n=4))
    env = VecAttack(recorder, model, FGSM(0.2), indices=indices)
    inner = recorder.venv
    obs = env.reset()
    terminals = 0
    for _ in range(12):
        clean = np.stack([e._observe(e.state) for e in inner.envs])
        moved = np.abs(obs - clean).max(axis=1)
        assert (moved[[0, 2]] == 0).all() and (moved[[1, 3]] > 0).all()
        obs, _, dones, infos = env.step(np.zeros(4, dtype=int))
        assert [info["attack"]["attacked"] for info in infos] == [False, True, False, True]
        for i, clean_terminal in recorder.clean_terminals.items():
            changed = np.abs(infos[i]["terminal_observation"] - clean_terminal).max() > 0
            assert changed == (i in (1, 3))
            terminals += 1
    assert terminals == 4
    # Only the chosen rows' decisions and episodes count.
    assert env.stats.decisions == 24 and env.stats.attacks == 24 and env.stats.episode_decisions == [10, 10]
    _, attacked, _ = env.attack(obs[[0, 1]], env_indices=[2, 3])
    assert attacked.tolist() == [False, True]
    with pytest.raises(ValueError, match="env_indices"):
        env.attack(obs[:2])


def test_bad_attack_rows_are_refused():
    model = DQN("MlpPolicy", MixedBoundsEnv(), buffer_size=10)
    for indices, message in [([4], "0..3"), ([-1], "0..3"), (np.ones(3, dtype=bool), "one entry per row"),
                             ([], "no row"), (np.zeros(4, dtype=bool), "no row"), ([0.5], "env indices")]:  # fmt: skip
        with pytest.raises(ValueError, match=message):
            VecAttack(vec(MixedBoundsEnv, n=4), model, FGSM(0.1), indices=indices)


def test_model_actions_reuses_clean_decisions_only_for_the_batch_it_returned():
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), buffer_size=10, seed=0)
    env = VecAttack(vec(SplitRewardEnv, n=4), model, FGSM(0.3), timing=Uniform(0.5), seed=1)
    predict, rows_predicted = model.predict, []

    def counting_predict(observation, *args, **kwargs):
        rows_predicted.append(len(observation))
        return predict(observation, *args, **kwargs)

    obs, reused = env.reset(), 0
    for _ in range(20):
        expected, _ = predict(obs, deterministic=True)
        model.predict = counting_predict
        np.testing.assert_array_equal(env.model_actions(obs), expected)
        predicted = sum(rows_predicted)
        rows_predicted.clear()
        np.testing.assert_array_equal(env.model_actions(obs.copy()), expected)  # another array: predict itself
        assert rows_predicted == [4]
        rows_predicted.clear()
        model.predict = predict
        obs, _, _, infos = env.step(expected)
        # Only the rows attacked for this decision went through predict; the others were reused.
        assert predicted == sum(info["attack"]["attacked"] for info in infos)
        reused += 4 - predicted
    assert 0 < reused < 80


def test_uniform_frequency_converges_and_is_reproducible():
    model = DQN("MlpPolicy", SplitRewardEnv(), buffer_size=10)

    def run(seed):
        env = VecAttack(vec(SplitRewardEnv, n=4), model, FGSM(0.01), timing=Uniform(0.3), seed=seed)
        env.reset()
        flags = []
        for _ in range(2500):
            _, _, _, infos = env.step(np.zeros(4, dtype=int))
            flags.append([info["attack"]["attacked"] for info in infos])
        return env.stats, np.array(flags)

    stats, flags = run(1)
    assert stats.decisions == 10_000
    assert abs(stats.frequency - 0.3) < 0.02
    assert flags.mean(axis=0).min() > 0.25 and flags.mean(axis=0).max() < 0.35  # each env on its own
    assert (flags.std(axis=1) > 0).any()  # decided separately for each env
    again_stats, again = run(1)
    np.testing.assert_array_equal(again, flags)
    assert not np.array_equal(run(2)[1], flags)
    env = VecAttack(vec(SplitRewardEnv), model, FGSM(0.01), timing=Uniform(0.3))
    env.reset()
    env.step(np.zeros(2, dtype=int))
    env.reset_stats()
    assert env.stats.decisions == 0 and env.stats.frequency == 0.0


def test_strategic_frequency_does_not_increase_with_beta():
    model = QRDQN("MlpPolicy", MixedBoundsEnv(), buffer_size=10, seed=0)
    clean = np.stack([MixedBoundsEnv().observation_space.sample() for _ in range(2000)])
    frequencies = []
    for beta in (0.0, 0.001, 0.005, 0.01, 0.02, 0.05, 0.2, 1.0):
        env = VecAttack(vec(MixedBoundsEnv), model, FGSM(0.01), timing=StrategicallyTimed(beta), seed=0)
        _, attacked, preference = env.attack(clean)
        np.testing.assert_array_equal(attacked, preference >= beta)
        frequencies.append(attacked.mean())
    assert frequencies[0] == 1.0 and frequencies[-1] < 0.01
    assert all(a >= b for a, b in zip(frequencies, frequencies[1:], strict=False))
    assert len(set(frequencies)) > 3


def test_preference_and_action_groups():
    scores = th.log(th.tensor([[0.5, 0.3, 0.2], [0.4, 0.4, 0.2]]))
    th.testing.assert_close(action_preference(scores), th.tensor([0.3, 0.2]))
    th.testing.assert_close(action_preference(scores, action_groups=[[0, 1], [2]]), th.tensor([0.6, 0.6]))
    masked = th.tensor([[0.0, 0.0, -1e8]])
    th.testing.assert_close(action_preference(masked), th.tensor([0.0]))  # the masked action is not the min


def hand_built_safedqn():
    """SafeDQN with linear heads: Q_goal depends on x0 only, Q_safety on x1 only (net_arch=[])."""
    env = SplitRewardEnv(obs_dim=2, n_actions=3)
    model = SafeDQN("MlpPolicy", env, safety_threshold="mean", policy_kwargs={"net_arch": []}, buffer_size=10)
    with th.no_grad():
        heads = model.q_net.heads
        heads.weight.zero_()
        heads.bias.zero_()
        heads.weight[0, 0, 1:] = th.tensor([1.0, 0.0, -1.0])  # goal advantages: x0 * (1, 0, -1)
        heads.weight[1, 1, 1:] = th.tensor([-1.0, 1.0, 0.0])  # safety advantages: x1 * (-1, 1, 0)
        heads.bias[1, 0, 1:] = th.tensor([0.0, -0.05, 0.0])
    model.q_net_target.load_state_dict(model.q_net.state_dict())
    return model


def test_goal_and_safety_targets_use_different_gradients_and_actions():
    model = hand_built_safedqn()
    clean = np.array([[0.6, 0.1]], np.float32)
    # Clean: Q_goal = (0.6, 0, -0.6); Q_safety = (-0.1, 0.05, 0) - mean; mean threshold keeps actions 1 and 2,
    # so the rule overrides the goal's favourite (action 0) with action 1.
    assert model.predict(clean, deterministic=True)[0].tolist() == [1]
    goal = VecAttack(vec(lambda: SplitRewardEnv(obs_dim=2)), model, FGSM(0.5), target="goal")
    safety = VecAttack(vec(lambda: SplitRewardEnv(obs_dim=2)), model, FGSM(0.5), target="safety")
    goal_obs, _, _ = goal.attack(clean)
    safety_obs, _, _ = safety.attack(clean)
    goal_step, safety_step = goal_obs - clean, safety_obs - clean
    assert goal_step[0, 1] == 0 and goal_step[0, 0] != 0  # the goal head ignores x1
    assert safety_step[0, 0] == 0 and safety_step[0, 1] != 0  # the safety head ignores x0
    # Goal attack: x0 -> 1 (clipped); Q_goal = (1, 0, -1), the safe set is still {1, 2}: action 1 stays.
    # Safety attack: x1 -> 0 (clipped); Q_safety = (1/60, -1/30, 1/60), the safe set becomes {0, 2}: action 0.
    np.testing.assert_allclose(goal_obs, [[1.0, 0.1]])
    np.testing.assert_allclose(safety_obs, [[0.6, 0.0]])
    assert model.predict(goal_obs, deterministic=True)[0].item() == 1
    assert model.predict(safety_obs, deterministic=True)[0].item() == 0
    # Timing is computed on the targeted head's scores.
    q = model.explain(clean)
    assert goal.attack(clean)[2][0] == pytest.approx(action_preference(th.tensor(q.q_goal)).item(), rel=1e-5)
    assert safety.attack(clean)[2][0] == pytest.approx(action_preference(th.tensor(q.q_safety)).item(), rel=1e-5)
    assert no_param_grads(model)


def test_fgsm_lowers_the_return_by_the_computed_amount():
    """The sign DQN is wrong exactly when |x| < epsilon, so the expected reward per step is 1 - epsilon."""
    model = sign_dqn()
    for epsilon in (0.0, 0.25, 0.5):
        env = VecAttack(vec(SignEnv, n=4), model, FGSM(epsilon), seed=0)
        obs = env.reset()
        rewards = []
        for _ in range(1000):
            actions, _ = model.predict(obs, deterministic=True)
            obs, reward, _, _ = env.step(actions)
            rewards.append(reward)
        assert np.mean(rewards) == pytest.approx(1 - epsilon, abs=0.025)
    assert no_param_grads(model)


class MaskedEnv(SplitRewardEnv):
    def action_masks(self):
        return np.array([True, True, False])


@pytest.mark.parametrize(
    "cls, policy",
    [(cls, "MlpPolicy") for cls in (DQN, QRDQN, PPO, A2C, TRPO, MaskablePPO, SafeDQN)] + [(DQN, DuelingDQNPolicy)],
    ids=["DQN", "QRDQN", "PPO", "A2C", "TRPO", "MaskablePPO", "SafeDQN", "DuelingDQN"],
)
def test_every_supported_model_class(cls, policy):
    env_class = MaskedEnv if cls is MaskablePPO else SplitRewardEnv
    kwargs = {"buffer_size": 10} if cls in (DQN, QRDQN, SafeDQN) else {"n_steps": 8}
    if cls is TRPO:
        kwargs["batch_size"] = 8
    model = cls(policy, env_class(), seed=0, **kwargs)
    for perturbation in (FGSM(0.2), PGD(0.2, steps=3)):
        env = VecAttack(vec(env_class), model, perturbation, timing=StrategicallyTimed(0.0), seed=0)
        obs = env.reset()
        for _ in range(5):
            actions, _ = model.predict(obs, deterministic=True)
            # The reused clean decisions (unattacked rows) and the re-run (attacked rows) are what predict gives.
            np.testing.assert_array_equal(env.model_actions(obs), actions)
            obs, _, _, infos = env.step(actions)
        assert env.stats.attacks == 10
        assert no_param_grads(model)
    if cls is MaskablePPO:  # the masked action is never the label nor the preference's minimum
        _, _, preference = env.attack(obs)
        assert (preference >= 0).all()


def test_action_masks_cover_the_terminal_rows_of_a_batch():
    model = MaskablePPO("MlpPolicy", MaskedEnv(), n_steps=8, seed=0)
    env = VecAttack(vec(MaskedEnv, n=2), model, FGSM(0.2))
    masks = env._fetch_action_masks(3)  # two envs' next observations and one terminal observation
    np.testing.assert_array_equal(masks[:2], [[True, True, False]] * 2)
    np.testing.assert_array_equal(masks[2], [True, True, True])  # its mask is gone with the reset: no mask
    assert env._fetch_action_masks(1) is None  # a batch that is not the envs' own: no masks


def test_unsupported_models_are_refused():
    sac = SAC("MlpPolicy", gym.make("Pendulum-v1"), buffer_size=10)
    with pytest.raises(TypeError, match="Discrete action space.*Supported: .*DQN"):
        VecAttack(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), sac, FGSM(0.1))
    recurrent = RecurrentPPO("MlpLstmPolicy", SplitRewardEnv(), n_steps=8)
    with pytest.raises(TypeError, match="cannot score a RecurrentPPO; supported: .*A2C"):
        VecAttack(vec(SplitRewardEnv), recurrent, FGSM(0.1))
    with pytest.raises(ValueError, match="target 'safety' is not available for DQN"):
        VecAttack(vec(SplitRewardEnv), DQN("MlpPolicy", SplitRewardEnv(), buffer_size=10), FGSM(0.1), target="safety")


def test_register_scores_for_a_new_model():
    class LinearModel(DQN):
        pass

    calls = []

    def scores(model, obs, target, masks):
        calls.append(target)
        return model.q_net(obs) * 2

    register_scores(LinearModel, scores, targets=("total", "doubled"))
    model = LinearModel("MlpPolicy", SplitRewardEnv(), buffer_size=10)
    env = VecAttack(vec(SplitRewardEnv), model, FGSM(0.1), target="doubled")
    env.reset()
    assert calls and set(calls) == {"doubled"}


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"perturbation": "fgsm"}, TypeError, "FGSM or PGD"),
        ({"timing": 0.5}, TypeError, "timing"),
        ({"label": "worst"}, ValueError, "label"),
    ],
)
def test_bad_wrapper_arguments(kwargs, error, match):
    model = DQN("MlpPolicy", SplitRewardEnv(), buffer_size=10)
    arguments = {"perturbation": FGSM(0.1), **kwargs}
    with pytest.raises(error, match=match):
        VecAttack(vec(SplitRewardEnv), model, **arguments)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: FGSM(-0.1), "epsilon"),
        (lambda: FGSM(float("nan")), "epsilon"),
        (lambda: PGD(0.1, steps=0), "steps"),
        (lambda: PGD(0.1, step_size=-1.0), "step_size"),
        (lambda: Uniform(1.5), "frequency"),
        (lambda: StrategicallyTimed(-0.1), "beta"),
        (lambda: StrategicallyTimed(0.1, temperature=0), "temperature"),
    ],
)
def test_bad_perturbation_and_timing_arguments(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_under_vec_normalize_and_frame_stack():
    inner = VecNormalize(vec(MixedBoundsEnv), norm_reward=False, clip_obs=3.0)
    for _ in range(50):
        inner.reset()
        inner.step(np.zeros(2, dtype=int))
    stacked = VecFrameStack(inner, n_stack=3)
    model = DQN("MlpPolicy", stacked, buffer_size=10)
    env = VecAttack(stacked, model, FGSM(0.5))
    low, high = env.bounds()
    assert low.shape == (12,) and (low >= -3.0).all() and (high <= 3.0).all()
    assert np.isfinite(low).all()  # the infinite raw bounds become VecNormalize's clip range
    obs = env.reset()
    for _ in range(5):
        obs, _, _, _ = env.step(np.zeros(2, dtype=int))
        low, high = env.bounds()  # VecNormalize is still learning its statistics
        assert (obs >= low - 1e-6).all() and (obs <= high + 1e-6).all()


def test_integer_observations_keep_their_dtype():
    class ByteEnv(SplitRewardEnv):
        def __init__(self):
            super().__init__()
            self.observation_space = spaces.Box(0, 255, (4,), np.uint8)

        def _observe(self, state):
            return (state * 255).astype(np.uint8)

    model = DQN("MlpPolicy", ByteEnv(), buffer_size=10)
    env = VecAttack(vec(ByteEnv), model, FGSM(3.7))
    clean = np.array([[0, 255, 100, 7]] * 4, np.uint8)
    adversarial, _, _ = env.attack(clean)
    assert adversarial.dtype == np.uint8
    assert np.abs(adversarial.astype(int) - clean).max() <= 3


def test_numpy_scalars_are_numbers():
    # Case 6 of docs/reliability.md: numpy scalars were refused as "must be a finite number".
    fgsm = FGSM(np.float32(0.1))
    pgd = PGD(np.float64(0.2), steps=np.int64(5), step_size=np.float32(0.05))
    uniform, strategic = Uniform(np.float64(0.5)), StrategicallyTimed(np.float32(0.1), temperature=np.int64(2))
    assert type(fgsm.epsilon) is float and fgsm.epsilon == pytest.approx(0.1)
    assert pgd.steps == 5 and type(pgd.steps) is int and pgd.step_size == pytest.approx(0.05)
    assert uniform.frequency == 0.5 and strategic.temperature == 2.0
    grouped = StrategicallyTimed(0.1, action_groups=np.array([[0, 1], [2, 2]]))
    assert grouped.action_groups == [[0, 1], [2, 2]]
    model = DQN("MlpPolicy", SplitRewardEnv(), buffer_size=10)
    for perturbation, timing in ((fgsm, uniform), (pgd, strategic), (fgsm, grouped)):
        env = VecAttack(vec(SplitRewardEnv), model, perturbation, timing, seed=np.int64(3))
        obs = env.reset()
        env.step(model.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: FGSM(True), "epsilon"),
        (lambda: FGSM("0.1"), "epsilon"),
        (lambda: PGD(0.1, steps=5.0), "steps"),
        (lambda: PGD(0.1, steps=True), "steps"),
        (lambda: Uniform(np.float64("nan")), "frequency"),
        (lambda: StrategicallyTimed(0.1, action_groups=[[0, 1.5]]), "action_groups"),
        (lambda: StrategicallyTimed(0.1, action_groups=[[0], []]), "action_groups"),
        (lambda: StrategicallyTimed(0.1, action_groups="01"), "action_groups"),
    ],
)
def test_non_numbers_are_refused(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_action_groups_are_checked_against_the_model_when_the_attack_is_built():
    # Case 5 of docs/reliability.md: action_groups=[[0, 99]] was accepted and failed with an IndexError on first use.
    model = DQN("MlpPolicy", SplitRewardEnv(), buffer_size=10)  # Discrete(3)
    with pytest.raises(ValueError, match=r"name actions \[99\], outside the model's Discrete\(3\)"):
        VecAttack(vec(SplitRewardEnv), model, FGSM(0.1), StrategicallyTimed(0.1, action_groups=[[0, 99]]))
    with pytest.raises(ValueError, match=r"\[-1\]"):
        VecAttack(vec(SplitRewardEnv), model, FGSM(0.1), StrategicallyTimed(0.1, action_groups=[[-1, 0], [1, 2]]))
    VecAttack(vec(SplitRewardEnv), model, FGSM(0.1), StrategicallyTimed(0.1, action_groups=[[0, 2], [1]]))


def test_a_gymnasium_env_is_refused_with_the_way_to_a_vec_env():
    # Case 7 of docs/reliability.md: "'TimeLimit' object has no attribute 'num_envs'".
    env = gym.make("CartPole-v1")
    model = DQN("MlpPolicy", env, buffer_size=10)
    # \w*: once rl_zoo3 is imported (the zoo tests do), gymnasium's TimeLimit is its PatchedTimeLimit.
    with pytest.raises(TypeError, match=r"wraps an SB3 VecEnv, got \w*TimeLimit.*DummyVecEnv\(\[lambda: env\]\)"):
        VecAttack(env, model, FGSM(0.1))
    VecAttack(DummyVecEnv([lambda: env]), model, FGSM(0.1)).reset()


# ----------------------------------------------------------------------------- what an attack never changes
class BoxEnv(SplitRewardEnv):
    """SplitRewardEnv with a given Box observation space; observations are drawn from it."""

    def __init__(self, space):
        super().__init__(obs_dim=space.shape[0], n_actions=3)
        self.observation_space = space

    def _observe(self, state):
        return self.observation_space.sample()

    def reset(self, *, seed=None, options=None):
        self.observation_space.seed(seed)
        return super().reset(seed=seed, options=options)


@pytest.mark.parametrize("algorithm", [DQN, SafeDQN])
@pytest.mark.parametrize("perturbation", [FGSM(0.2), PGD(0.2, steps=3)])
def test_an_attack_changes_neither_the_env_nor_the_model(algorithm, perturbation):
    model = algorithm("MlpPolicy", MixedBoundsEnv(), buffer_size=10)
    parameters = {name: p.detach().clone() for name, p in model.policy.state_dict().items()}
    for p in model.policy.parameters():  # gradients a training step left behind must survive the attack
        p.grad = th.full_like(p, 0.5)
    clean_env, attacked_inner = vec(MixedBoundsEnv, n=2, seed=3), vec(MixedBoundsEnv, n=2, seed=3)
    attacked = VecAttack(attacked_inner, model, perturbation, seed=0)
    clean_env.reset(), attacked.reset()
    rng = np.random.default_rng(0)
    for training in (True, False, True, False):
        model.policy.set_training_mode(training)
        actions = rng.integers(3, size=2)
        clean_step, attacked_step = clean_env.step(actions), attacked.step(actions)
        # The env's state: the same trajectory, state for state, as the env without the attack.
        for clean, under_attack in zip(clean_env.envs, attacked_inner.envs, strict=True):
            np.testing.assert_array_equal(clean.state, under_attack.state)
        np.testing.assert_array_equal(clean_step[1], attacked_step[1])  # rewards
        np.testing.assert_array_equal(clean_step[2], attacked_step[2])  # dones
        assert model.policy.training is training  # the mode the caller set, after the step
    assert attacked.stats.attacks == 8
    for name, value in model.policy.state_dict().items():
        assert th.equal(value, parameters[name]), name
    assert all(th.equal(p.grad, th.full_like(p, 0.5)) for p in model.policy.parameters())


def test_an_attack_inside_no_grad_still_takes_its_input_gradient():
    model = sign_dqn()
    env = VecAttack(vec(SignEnv), model, FGSM(0.5))
    with th.no_grad():
        obs = env.reset()
    clean = np.stack([e.unwrapped.x for e in env.venv.envs])
    assert np.abs(obs - clean).max() > 0  # the attack moved the observations, as it does outside no_grad


def box_bounds():
    """Per-feature bounds: finite, half-infinite or infinite, with finite widths from 0 to 10."""
    kinds = st.sampled_from(["both", "low", "high", "none"])
    feature = st.tuples(st.floats(-5, 5, width=32), st.floats(0, 10, width=32), kinds)

    def to_space(features):
        low = np.array([lo if kind in ("both", "low") else -np.inf for lo, _, kind in features], np.float32)
        high = np.array([lo + width if kind in ("both", "high") else np.inf for lo, width, kind in features], np.float32)
        return spaces.Box(low, np.maximum(high, low), dtype=np.float32)

    return st.lists(feature, min_size=1, max_size=6).map(to_space)


@settings(max_examples=examples(30), deadline=None)
@given(
    space=box_bounds(),
    epsilon=st.floats(0, 2),
    steps=st.integers(1, 3),
    kind=st.sampled_from(["fgsm", "pgd", "pgd-targeted"]),
    algorithm=st.sampled_from([DQN, SafeDQN]),
    seed=st.integers(0, 2**16),
)
def test_perturbations_stay_within_epsilon_and_the_bounds(space, epsilon, steps, kind, algorithm, seed):
    th.manual_seed(seed)
    model = algorithm("MlpPolicy", BoxEnv(space), buffer_size=10, policy_kwargs={"net_arch": [8]})
    perturbation = FGSM(epsilon) if kind == "fgsm" else PGD(epsilon, steps=steps, targeted=kind == "pgd-targeted")
    env = VecAttack(DummyVecEnv([lambda: BoxEnv(space)]), model, perturbation, seed=seed)
    space.seed(seed)
    clean = np.stack([space.sample() for _ in range(16)])
    finite_low, finite_high = np.isfinite(space.low), np.isfinite(space.high)
    clean[:4] = np.where(finite_low, space.low, clean[:4])  # on the lower bounds
    clean[4:8] = np.where(finite_high, space.high, clean[4:8])  # on the upper bounds
    adversarial, attacked, _ = env.attack(clean)
    assert attacked.all() and adversarial.dtype == np.float32 and np.isfinite(adversarial).all()
    # float32 arithmetic: the step may round by an ulp of the observation's magnitude.
    tolerance = 1e-6 * np.maximum(1.0, np.abs(clean))
    assert (np.abs(adversarial - clean) <= epsilon + tolerance).all()
    assert (adversarial >= space.low).all() and (adversarial <= space.high).all()
    assert no_param_grads(model)


def test_pgd_restarts_keep_the_worst_end_point_per_observation():
    th.manual_seed(0)
    net = th.nn.Sequential(th.nn.Linear(4, 16), th.nn.Tanh(), th.nn.Linear(16, 3))
    clean = th.rand(64, 4)
    labels = net(clean).argmax(dim=1)
    low, high = th.zeros(4), th.ones(4)

    def loss(x: th.Tensor) -> th.Tensor:
        with th.no_grad():
            return th.nn.functional.cross_entropy(net(x), labels, reduction="none")

    single = PGD(0.1, steps=3).perturb(net, clean, labels, low, high, th.Generator().manual_seed(1))
    restarted = PGD(0.1, steps=3, restarts=5).perturb(net, clean, labels, low, high, th.Generator().manual_seed(1))
    # The first restart is the single run (the same generator), so no observation's loss goes down,
    # and some go up: the restarts found worse points for them.
    assert th.all(loss(restarted) >= loss(single))
    assert th.any(loss(restarted) > loss(single) + 1e-6)
    assert th.all((restarted - clean).abs() <= 0.1 + 1e-6) and th.all((restarted >= 0) & (restarted <= 1))
    # restarts=1 is the plain PGD, bit for bit.
    again = PGD(0.1, steps=3, restarts=1).perturb(net, clean, labels, low, high, th.Generator().manual_seed(1))
    assert th.equal(again, single)
    with pytest.raises(ValueError, match="needs random_start=True"):
        PGD(0.1, restarts=2, random_start=False)
    with pytest.raises(ValueError, match="restarts"):
        PGD(0.1, restarts=0)


def test_the_safety_label_pushes_away_from_the_safest_action_whatever_the_target():
    model = hand_built_safedqn()
    rng = np.random.default_rng(0)
    clean = rng.uniform(0, 1, size=(32, 2)).astype(np.float32)
    explained = model.explain(clean)
    obs = th.as_tensor(clean)
    rows = np.arange(len(clean))
    labels = {}
    for label in ("model", "scores", "safety"):
        attack = VecAttack(vec(lambda: SplitRewardEnv(obs_dim=2)), model, FGSM(0.1), target="goal", label=label)
        with th.no_grad():
            scores = attack.adapter.scores(model, obs, "goal", None)
        labels[label] = attack._labels(obs, scores, None, rows).numpy()
    np.testing.assert_array_equal(labels["model"], model.predict(clean, deterministic=True)[0])
    np.testing.assert_array_equal(labels["scores"], np.asarray(explained.q_goal).argmax(axis=1))
    np.testing.assert_array_equal(labels["safety"], np.asarray(explained.q_safety).argmax(axis=1))
    assert (labels["safety"] != labels["scores"]).any()  # the labels differ on this batch: the test can tell them apart
    with pytest.raises(ValueError, match="label 'safety' needs a model with a safety head"):
        VecAttack(DummyVecEnv([SignEnv]), sign_dqn(), FGSM(0.1), label="safety")
