"""Lossless resume: a run saved with its replay buffer at any step, loaded, and continued with
``learn(remaining, reset_num_timesteps=False)`` continues every schedule as one uninterrupted run does."""

import copy

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_safedqn import SafeDQN
from tests.envs import SplitRewardEnv

TOTAL = 120
#: train_freq 4 with a learning-rate schedule, a target update every 7 calls and a decaying epsilon:
#: every schedule has a phase that an off-by-one at the resume would shift.
SETTINGS = dict(
    learning_starts=20, buffer_size=1000, batch_size=16, train_freq=4, target_update_interval=7, exploration_fraction=0.6,
    learning_rate=lambda progress: 1e-3 * progress, seed=0,
)  # fmt: skip


class ScheduleRecorder(BaseCallback):
    """The model's schedules at every step, as callbacks after SafeDQN's step bookkeeping see them."""

    def __init__(self) -> None:
        super().__init__()
        self.records: dict[int, dict[str, float]] = {}

    def _on_step(self) -> bool:
        self.records[self.model.num_timesteps] = self.model.schedule_state()
        return True


class SaveAndStop(BaseCallback):
    """Save the model and its replay buffer at one step, as CheckpointCallback would, and stop training there."""

    def __init__(self, at_call: int, path, keep_env_and_rngs: bool = False) -> None:
        super().__init__()
        self.at_call, self.path, self.keep_env_and_rngs = at_call, path, keep_env_and_rngs

    def _on_step(self) -> bool:
        if self.n_calls < self.at_call:
            return True
        self.model.save(self.path / "model.zip")
        self.model.save_replay_buffer(self.path / "buffer.pkl")
        if self.keep_env_and_rngs:  # what a save does not hold: the env's state and the random generators
            self.env_copy = copy.deepcopy(self.model.get_env())
            self.rngs = (np.random.get_state(), th.get_rng_state(), copy.deepcopy(self.model.action_space.np_random))
        return False


class Dumps(KVWriter):
    def __init__(self) -> None:
        self.rows: list[tuple[int, dict]] = []

    def write(self, key_values, key_excluded, step=0) -> None:
        self.rows.append((step, {k: v for k, v in key_values.items() if not k.startswith("time/")}))


def make_env(n_envs):
    return DummyVecEnv([SplitRewardEnv] * n_envs)


def capture_logs(model):
    dumps = Dumps()
    model.set_logger(Logger(None, [dumps]))
    return dumps


def parameters(model):
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


def uninterrupted(n_envs, settings=SETTINGS):
    model = SafeDQN("MlpPolicy", make_env(n_envs), **settings)
    dumps, recorder = capture_logs(model), ScheduleRecorder()
    model.learn(TOTAL, callback=recorder, log_interval=1)
    return model, recorder.records, dumps.rows


def interrupted(n_envs, at_call, path, keep_env_and_rngs=False, settings=SETTINGS):
    model = SafeDQN("MlpPolicy", make_env(n_envs), **settings)
    saver = SaveAndStop(at_call, path, keep_env_and_rngs)
    capture_logs(model)
    model.learn(TOTAL, callback=[ScheduleRecorder(), saver], log_interval=1)
    if keep_env_and_rngs:
        loaded = SafeDQN.load(path / "model.zip", env=saver.env_copy, force_reset=False)
        np_state, th_state, action_rng = saver.rngs
        np.random.set_state(np_state)
        th.set_rng_state(th_state)
        loaded.action_space._np_random = action_rng
    else:
        loaded = SafeDQN.load(path / "model.zip", env=make_env(n_envs))
    loaded.load_replay_buffer(path / "buffer.pkl")
    dumps, recorder = capture_logs(loaded), ScheduleRecorder()
    loaded.learn(TOTAL - loaded.num_timesteps, callback=recorder, log_interval=1, reset_num_timesteps=False)
    return loaded, recorder.records, dumps.rows


# n_envs 1: step 40 ends a rollout (and an episode), step 42 is inside both; n_envs 2: call 20 ends a rollout at 40 env steps.
@pytest.mark.parametrize("n_envs, at_call", [(1, 40), (1, 42), (2, 20), (2, 21)])
def test_resume_continues_every_schedule(tmp_path, n_envs, at_call):
    reference, expected, expected_logs = uninterrupted(n_envs)
    resumed, records, logs = interrupted(n_envs, at_call, tmp_path)
    resumed_at = at_call * n_envs
    assert min(records) == resumed_at + n_envs and max(records) == max(expected)
    for step, state in records.items():
        assert state == expected[step], f"step {step}"
    assert resumed.schedule_state() == reference.schedule_state()
    assert resumed.replay_buffer.pos == reference.replay_buffer.pos  # no transition lost at the resume
    if resumed_at % 10 == 0:  # the resume falls between episodes (of 10 steps), so the episodes align too
        assert resumed._episode_num == reference._episode_num
        # The logger's step continues. A row due at the saved step itself is written on resume, without the
        # values recorded before the save (SB3 does not save the logger's pending values).
        after = [(step, row) for step, row in expected_logs if step >= resumed_at]
        assert [step for step, _ in logs] == [step for step, _ in after]
        for (step, row), (_, expected_row) in zip(logs, after, strict=True):
            for key in ("train/n_updates", "rollout/exploration_rate", "train/learning_rate"):
                assert step == resumed_at or row.get(key) == expected_row.get(key), key


EPISODIC = {**SETTINGS, "train_freq": (2, "episode"), "gradient_steps": -1}  # trains after every 2 episodes


@pytest.mark.parametrize("n_envs, at_call, settings", [(1, 42, SETTINGS), (2, 21, SETTINGS), (1, 55, EPISODIC)])
def test_resume_with_the_env_and_the_generators_restored_is_bit_exact(tmp_path, n_envs, at_call, settings):
    """What a save keeps plus the env's state and the global RNGs is everything: the weights come out identical.

    (With train_freq in episodes the training phase follows the episodes, that is, the env's state: only
    with the env kept does a resume inside an episode continue it exactly.)"""
    reference, expected, expected_logs = uninterrupted(n_envs, settings)
    resumed, records, logs = interrupted(n_envs, at_call, tmp_path, keep_env_and_rngs=True, settings=settings)
    assert th.equal(parameters(resumed), parameters(reference))
    assert records == {step: state for step, state in expected.items() if step > at_call * n_envs}
    assert logs == [(step, row) for step, row in expected_logs if step > at_call * n_envs]  # no row due at the save
    np.testing.assert_array_equal(resumed.replay_buffer.observations, reference.replay_buffer.observations)
    np.testing.assert_array_equal(resumed.replay_buffer.safety_rewards, reference.replay_buffer.safety_rewards)


def test_learn_again_after_a_callback_stopped_training_continues_the_rollout():
    """The same bookkeeping covers an in-memory stop: learn(..., reset_num_timesteps=False) picks up mid-rollout."""
    reference, expected, _ = uninterrupted(1)

    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.num_timesteps != 42

    model = SafeDQN("MlpPolicy", make_env(1), **SETTINGS)
    capture_logs(model)
    model.learn(TOTAL, callback=StopAt(), log_interval=1)
    assert model.num_timesteps == 42
    model.learn(TOTAL - 42, log_interval=1, reset_num_timesteps=False)
    assert model.schedule_state() == reference.schedule_state()
    assert th.equal(parameters(model), parameters(reference))  # nothing else differs: same process, same env


def test_checkpoint_callback_checkpoints_resume_losslessly(tmp_path):
    """SB3's CheckpointCallback, which the experiments use, saves mid-step; the resumed run still matches."""
    reference, expected, _ = uninterrupted(1)
    model = SafeDQN("MlpPolicy", make_env(1), **SETTINGS)
    capture_logs(model)
    model.learn(TOTAL, callback=CheckpointCallback(30, str(tmp_path), save_replay_buffer=True), log_interval=1)
    loaded = SafeDQN.load(tmp_path / "rl_model_90_steps.zip", env=make_env(1))
    loaded.load_replay_buffer(tmp_path / "rl_model_replay_buffer_90_steps.pkl")
    capture_logs(loaded)
    recorder = ScheduleRecorder()
    loaded.learn(TOTAL - 90, callback=recorder, reset_num_timesteps=False, log_interval=1)
    assert all(state == expected[step] for step, state in recorder.records.items())
    assert loaded.schedule_state() == reference.schedule_state()
