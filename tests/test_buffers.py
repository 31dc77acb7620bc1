"""SafetyReplayBuffer and SafetyDictReplayBuffer: the safety reward survives every path through the buffer."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_safedqn import SafeDQN, SafetyRewardError
from sb3_safedqn.common.buffers import SafetyDictReplayBuffer, SafetyNStepReplayBuffer, SafetyReplayBuffer
from tests.envs import SplitRewardEnv

OBS_SPACE = spaces.Box(-10.0, 10.0, (3,), np.float32)
ACTION_SPACE = spaces.Discrete(4)


def fill(buffer, n_envs, steps, key="safety_reward", truncate_every=None):
    """Add transitions whose fields encode (step, env) so that samples can be traced back."""
    for t in range(steps):
        obs = np.array([[t, e, 0] for e in range(n_envs)], np.float32)
        next_obs = obs + np.array([1, 0, 0], np.float32)
        actions = np.array([(t + e) % 4 for e in range(n_envs)])
        safety = np.array([-0.5 * ((t + e) % 3) for e in range(n_envs)], np.float32)
        goal = np.array([0.01 * t + e for e in range(n_envs)], np.float32)
        dones = np.array([truncate_every is not None and t % truncate_every == truncate_every - 1] * n_envs)
        infos = [{key: float(safety[e]), "TimeLimit.truncated": bool(dones[e])} for e in range(n_envs)]
        buffer.add(obs, next_obs, actions, goal + safety, dones, infos)


def check_samples(samples, buffer_size_per_env):
    obs = samples.observations.numpy()
    t, e = obs[:, 0].astype(int), obs[:, 1].astype(int)
    expected_safety = -0.5 * ((t + e) % 3)
    expected_goal = 0.01 * t + e
    np.testing.assert_allclose(samples.safety_rewards.numpy().ravel(), expected_safety, atol=1e-6)
    np.testing.assert_allclose(samples.goal_rewards.numpy().ravel(), expected_goal, atol=1e-5)
    np.testing.assert_allclose(samples.rewards.numpy().ravel(), expected_goal + expected_safety, atol=1e-5)
    np.testing.assert_array_equal(samples.actions.numpy().ravel(), (t + e) % 4)
    np.testing.assert_array_equal(samples.next_observations.numpy()[:, 0], t + 1)


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("optimize_memory_usage", [False, True])
def test_round_trip(n_envs, optimize_memory_usage):
    buffer = SafetyReplayBuffer(
        40, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=n_envs, optimize_memory_usage=optimize_memory_usage,
        handle_timeout_termination=not optimize_memory_usage,
    )  # fmt: skip
    fill(buffer, n_envs, steps=60)  # wraps around the ring
    for _ in range(5):
        check_samples(buffer.sample(64), 40 // n_envs)


def test_timeouts_are_not_dones():
    buffer = SafetyReplayBuffer(50, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=1, handle_timeout_termination=True)
    fill(buffer, 1, steps=30, truncate_every=5)
    samples = buffer.sample(200)
    assert samples.dones.sum() == 0  # every done here was a truncation
    check_samples(samples, 50)


def test_extend_matches_add():
    added = SafetyReplayBuffer(20, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=2)
    fill(added, 2, steps=10)
    extended = SafetyReplayBuffer(20, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=2)
    batch = [added.observations[:10], added.next_observations[:10], added.actions[:10], added.rewards[:10], added.dones[:10]]
    infos = [[{"safety_reward": float(s)} for s in row] for row in added.safety_rewards[:10]]
    extended.extend(*batch, infos)
    np.testing.assert_array_equal(extended.safety_rewards, added.safety_rewards)
    check_samples(extended.sample(32), 10)


def test_missing_or_bad_key_raises_before_storing():
    buffer = SafetyReplayBuffer(10, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=2, safety_key="cost_part")
    obs = np.zeros((2, 3), np.float32)
    with pytest.raises(SafetyRewardError, match=r"'cost_part'.*keys present: \['is_success', 'safety_reward'\]"):
        buffer.add(
            obs, obs, np.zeros(2), np.zeros(2), np.zeros(2), [{"cost_part": 0.0}, {"safety_reward": 0, "is_success": 1}]
        )
    assert buffer.pos == 0
    for bad in (float("nan"), float("inf"), "low", None, True):
        with pytest.raises(SafetyRewardError, match="finite real number"):
            buffer.add(obs, obs, np.zeros(2), np.zeros(2), np.zeros(2), [{"cost_part": 0.0}, {"cost_part": bad}])
    buffer.add(obs, obs, np.zeros(2), np.zeros(2), np.zeros(2), [{"cost_part": np.float32(-1)}, {"cost_part": np.array(-0.5)}])
    np.testing.assert_array_equal(buffer.safety_rewards[0], [-1.0, -0.5])


def test_dict_buffer_round_trip():
    space = spaces.Dict({"a": OBS_SPACE, "b": spaces.Box(0, 1, (2,), np.float32)})
    buffer = SafetyDictReplayBuffer(30, space, ACTION_SPACE, "cpu", n_envs=2)
    for t in range(20):
        obs = {"a": np.array([[t, e, 0] for e in range(2)], np.float32), "b": np.zeros((2, 2), np.float32)}
        safety = np.array([-0.5 * ((t + e) % 3) for e in range(2)])
        buffer.add(obs, obs, np.zeros(2), 1.0 + safety, np.zeros(2), [{"safety_reward": s} for s in safety])
    samples = buffer.sample(64)
    t, e = samples.observations["a"][:, 0].numpy().astype(int), samples.observations["a"][:, 1].numpy().astype(int)
    np.testing.assert_allclose(samples.safety_rewards.numpy().ravel(), -0.5 * ((t + e) % 3))
    np.testing.assert_allclose(samples.goal_rewards.numpy().ravel(), 1.0, atol=1e-6)


def test_save_and_load_replay_buffer(tmp_path):
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), learning_starts=50, buffer_size=500, seed=0)
    model.learn(120)
    path = tmp_path / "buffer.pkl"
    model.save_replay_buffer(path)
    fresh = SafeDQN("MlpPolicy", SplitRewardEnv(), buffer_size=500, seed=1)
    fresh.load_replay_buffer(path)
    np.testing.assert_array_equal(fresh.replay_buffer.safety_rewards, model.replay_buffer.safety_rewards)
    assert fresh.replay_buffer.pos == model.replay_buffer.pos
    assert (fresh.replay_buffer.safety_rewards[: model.replay_buffer.pos] < 0).any()
    other_key = SafeDQN("MlpPolicy", SplitRewardEnv(), buffer_size=500, safety_key="cost")
    with pytest.raises(ValueError, match="stored info\\['safety_reward'\\]"):
        other_key.load_replay_buffer(path)


def test_vec_normalize_scales_both_parts_alike():
    venv = VecNormalize(DummyVecEnv([SplitRewardEnv]), norm_obs=False, norm_reward=True, gamma=0.9)
    model = SafeDQN("MlpPolicy", venv, learning_starts=50, buffer_size=500, seed=0)
    model.learn(300)
    samples = model.replay_buffer.sample(256, env=venv)
    scale = 1.0 / np.sqrt(venv.ret_rms.var + venv.epsilon)
    assert scale != pytest.approx(1.0)
    raw = model.replay_buffer.safety_rewards.ravel()
    assert set(np.round(samples.safety_rewards.numpy().ravel() / scale, 4)) <= set(np.round(raw, 4))
    np.testing.assert_allclose(
        (samples.goal_rewards + samples.safety_rewards).numpy(),
        np.clip(samples.rewards.numpy(), -10, 10),
        rtol=1e-4,
        atol=1e-6,
    )
    # The unscaled safety parts are exactly the env's (0 or -0.5).
    assert set(np.unique(raw)) <= {0.0, -0.5}
    assert th.all(samples.safety_rewards <= 0)


# ------------------------------------------------------------------- values float32 cannot hold; positive safety parts
@pytest.mark.parametrize(
    "safety, reward, error, match",
    [
        (-1e39, -1e39, SafetyRewardError, "beyond float32's finite range"),
        (0.0, 1e39, ValueError, "reward of env 1 is 1e\\+39.*float32"),
        (0.0, -np.inf, ValueError, "reward of env 1 is -inf"),
        (0.0, np.nan, ValueError, "reward of env 1 is nan"),
        (-3e38, 3e38, ValueError, "goal part of the reward of env 1"),  # goal = 6e38
        (0.5, 0.5, SafetyRewardError, "must be <= 0"),
        (1e39, 1e39, SafetyRewardError, "must be <= 0"),
    ],
)
def test_values_the_buffer_cannot_store_faithfully_are_refused(safety, reward, error, match):
    buffer = SafetyReplayBuffer(10, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=2)
    obs = np.zeros((2, 3), np.float32)
    with pytest.raises(error, match=match):
        infos = [{"safety_reward": 0.0}, {"safety_reward": safety}]
        buffer.add(obs, obs, np.zeros(2), np.array([0.0, reward]), np.zeros(2), infos)
    assert buffer.pos == 0 and not buffer.full
    assert np.isfinite(buffer.rewards).all() and np.isfinite(buffer.safety_rewards).all()


def test_a_positive_safety_reward_is_refused_during_learn():
    class BonusEnv(SplitRewardEnv):
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            return obs, reward + 0.5, terminated, truncated, {**info, "safety_reward": 0.5}

    model = SafeDQN("MlpPolicy", BonusEnv(), learning_starts=5, buffer_size=50, seed=0)
    with pytest.raises(SafetyRewardError, match=r"info\['safety_reward'\] of env 0 is 0.5.*<= 0.*CostToSafetyReward"):
        model.learn(10)


def test_a_refused_replay_buffer_leaves_the_model_working(tmp_path):
    from stable_baselines3 import DQN

    dqn = DQN("MlpPolicy", SplitRewardEnv(), learning_starts=10, buffer_size=100, seed=0).learn(20)
    dqn.save_replay_buffer(tmp_path / "plain.pkl")
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), learning_starts=10, buffer_size=100, batch_size=8, seed=0).learn(20)
    buffer = model.replay_buffer
    with pytest.raises(ValueError, match="holds no safety rewards"):
        model.load_replay_buffer(tmp_path / "plain.pkl")
    assert model.replay_buffer is buffer
    model.learn(20, reset_num_timesteps=False)  # trains on its own buffer, as before
    assert model.replay_buffer.pos == 40


# ----------------------------------------------------------------------------- n-step returns of both parts
def _nstep_buffer(rows, n_steps=3, gamma=0.5, size=20):
    """A one-env n-step buffer holding ``rows``: (goal part, safety part, terminated, truncated) per step;
    observation i is [i], so that next_observations tell which step a window ended at."""
    space = spaces.Box(-1e3, 1e3, (1,), np.float32)
    buffer = SafetyNStepReplayBuffer(size, space, spaces.Discrete(2), n_steps=n_steps, gamma=gamma)
    for i, (goal, safety, terminated, truncated) in enumerate(rows):
        info = {"safety_reward": safety, "TimeLimit.truncated": truncated}
        buffer.add(np.array([[i]], np.float32), np.array([[i + 1]], np.float32), np.array([[0]]),
                   np.array([goal + safety], np.float32), np.array([terminated or truncated]), [info])  # fmt: skip
    return buffer


def test_n_step_returns_of_both_parts_match_a_hand_computation():
    g = 0.5
    #        goal   safety  terminated truncated
    rows = [(0.1, 0.0, False, False),   # 0
            (0.2, -0.5, False, False),  # 1
            (0.3, 0.0, False, False),   # 2
            (1.0, 0.0, True, False),    # 3: the goal, terminal
            (0.1, -1.0, False, False),  # 4
            (0.2, 0.0, False, True),    # 5: truncated at the step limit
            (0.4, -0.5, False, False),  # 6
            (0.5, 0.0, False, False),   # 7
            (0.6, -1.0, False, False),  # 8: the last step written (its episode still runs)
            ]  # fmt: skip
    buffer = _nstep_buffer(rows, gamma=g)
    samples = buffer._get_samples(np.array([0, 2, 3, 4, 6, 7]))
    expected = {  # start: (goal return, safety return, steps in the window, done)
        0: (0.1 + g * 0.2 + g**2 * 0.3, g * -0.5, 3, 0.0),
        2: (0.3 + g * 1.0, 0.0, 2, 1.0),  # the termination ends the window: no bootstrap
        3: (1.0, 0.0, 1, 1.0),
        4: (0.1 + g * 0.2, -1.0, 2, 0.0),  # the truncation ends it: bootstrap from s_6
        6: (0.4 + g * 0.5 + g**2 * 0.6, -0.5 + g**2 * -1.0, 3, 0.0),
        7: (0.5 + g * 0.6, g * -1.0, 2, 0.0),  # the write position ends it
    }
    for row, start in enumerate([0, 2, 3, 4, 6, 7]):
        goal, safety, steps, done = expected[start]
        assert samples.goal_rewards[row, 0].item() == pytest.approx(goal, abs=1e-6), start
        assert samples.safety_rewards[row, 0].item() == pytest.approx(safety, abs=1e-6), start
        assert samples.rewards[row, 0].item() == pytest.approx(goal + safety, abs=1e-6), start
        assert samples.discounts[row, 0].item() == pytest.approx(g**steps), start
        assert samples.dones[row, 0].item() == done, start
        assert samples.next_observations[row, 0].item() == start + steps, start  # s_{t+k}
        assert samples.observations[row, 0].item() == start
    assert buffer.timeouts[8, 0] == 0  # the write position's temporary end is undone


def test_one_step_windows_are_the_one_step_buffer():
    rows = [(0.1 * i, -0.5 * (i % 3 == 0), i % 4 == 3, False) for i in range(12)]
    one, plain = _nstep_buffer(rows, n_steps=1), SafetyReplayBuffer(20, spaces.Box(-1e3, 1e3, (1,), np.float32),
                                                                     spaces.Discrete(2))  # fmt: skip
    for i, (goal, safety, terminated, _truncated) in enumerate(rows):
        plain.add(np.array([[i]], np.float32), np.array([[i + 1]], np.float32), np.array([[0]]),
                  np.array([goal + safety], np.float32), np.array([terminated]), [{"safety_reward": safety}])  # fmt: skip
    batch = np.arange(11)
    a, b = one._get_samples(batch), plain._get_samples(batch)
    for field in ("observations", "next_observations", "dones", "rewards", "goal_rewards", "safety_rewards"):
        assert th.allclose(getattr(a, field), getattr(b, field)), field
    assert th.allclose(a.discounts, th.full((11, 1), 0.5))


def test_n_step_parts_follow_vec_normalize_like_the_one_step_buffer():
    venv = VecNormalize(DummyVecEnv([SplitRewardEnv]), norm_obs=False, norm_reward=True, gamma=0.9)
    model = SafeDQN("MlpPolicy", venv, n_steps=3, gamma=0.9, learning_starts=20, buffer_size=500, batch_size=8, seed=0)
    model.learn(200)
    buffer = model.replay_buffer
    assert isinstance(buffer, SafetyNStepReplayBuffer) and buffer.n_steps == 3 and buffer.gamma == 0.9
    np.random.seed(1)
    samples = buffer.sample(64, env=venv)
    np.random.seed(1)  # the same transitions, unscaled
    raw = buffer.sample(64)
    scale = float(1.0 / np.sqrt(venv.ret_rms.var + venv.epsilon))
    assert raw.safety_rewards.min() < 0 and scale != pytest.approx(1.0)
    assert th.allclose(samples.safety_rewards, raw.safety_rewards * scale, atol=1e-6)
    assert th.allclose(samples.goal_rewards, raw.goal_rewards * scale, atol=1e-6)
    assert th.allclose(samples.goal_rewards + samples.safety_rewards, samples.rewards, atol=1e-5)  # no clipping here
