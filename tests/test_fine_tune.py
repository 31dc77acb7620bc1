"""Robust fine-tuning (``fine_tune``): the warm start of SA-DQN and RADIAL-DQN as one call, for SafeDQN and RobustDQN."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import LinearSchedule

from sb3_safedqn import RobustDQN, SafeDQN
from sb3_safedqn.attacks import PGD
from sb3_safedqn.common.buffers import SafetyReplayBuffer
from sb3_safedqn.robust import AdversarialTraining, SARegularizer
from tests.envs import SplitRewardEnv
from tests.test_resume import SaveAndStop, ScheduleRecorder, make_env, parameters

OBS_DIM = 4
COMMON = dict(learning_starts=30, batch_size=16, policy_kwargs={"net_arch": [16]}, seed=0, target_update_interval=50)


def natural(cls, tmp_path, steps=200, **kwargs):
    model = cls("MlpPolicy", SplitRewardEnv(OBS_DIM, 3), **{**COMMON, **kwargs}).learn(steps)
    model.save(tmp_path / "natural.zip")
    model.save_replay_buffer(tmp_path / "natural.pkl")
    return model


class ActionsBeforeTraining(BaseCallback):
    """The actions taken while the model has not trained yet, and its greedy action at each next observation."""

    def __init__(self) -> None:
        super().__init__()
        self.taken, self.greedy_next = [], []

    def _on_step(self) -> bool:
        if self.model.num_timesteps <= self.model.learning_starts:
            self.taken.append(int(self.locals["actions"][0]))
            # The step is finished before the callbacks run (ResumableOffPolicy): _last_obs is the next observation.
            self.greedy_next.append(int(self.model.predict(self.model._last_obs, deterministic=True)[0][0]))
        return True


@pytest.mark.parametrize("cls", [SafeDQN, RobustDQN])
def test_fine_tune_sets_the_defence_and_a_fine_tuning_schedule_and_save_load_keeps_them(tmp_path, cls):
    natural(cls, tmp_path, exploration_fraction=0.5)
    model = cls.load(tmp_path / "natural.zip", env=SplitRewardEnv(OBS_DIM, 3))
    before = parameters(model).clone()
    robust = SARegularizer(0.05, solver="crown-ibp", epsilon_schedule=(0.2, 0.8))
    rates, epsilons = [], []

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            rates.append(self.model.exploration_rate)
            epsilons.append(self.model.robust_epsilon)
            return True

    model.fine_tune(200, robust=robust, exploration_initial_eps=0.2, exploration_final_eps=0.0, exploration_fraction=0.5,
                    callback=Record())  # fmt: skip
    assert model.num_timesteps == 200 and model.robust == robust and model.warmup_with_policy
    assert rates[0] == pytest.approx(0.2, abs=0.01) and rates[-1] == 0.0  # the fine-tuning schedule, over its budget
    assert epsilons[30] == 0.0 and epsilons[-1] == 0.05 and 0 < epsilons[100] < 0.05  # the robust ramp, over the budget
    assert not th.equal(parameters(model), before)  # it trained
    assert type(model.replay_buffer) is (SafetyReplayBuffer if cls is SafeDQN else type(model.replay_buffer))
    model.save(tmp_path / "tuned.zip")
    loaded = cls.load(tmp_path / "tuned.zip", env=SplitRewardEnv(OBS_DIM, 3))
    assert loaded.robust == robust and loaded.warmup_with_policy and loaded.learning_starts == model.learning_starts
    assert (loaded.exploration_initial_eps, loaded.exploration_final_eps, loaded.exploration_fraction) == (0.2, 0.0, 0.5)
    assert repr(loaded.exploration_schedule) == repr(LinearSchedule(0.2, 0.0, 0.5))
    assert loaded.schedule_state() == model.schedule_state()


@pytest.mark.parametrize("cls", [SafeDQN, RobustDQN])
def test_the_warm_up_is_the_models_own_experience_and_a_loaded_buffer_skips_it(tmp_path, cls):
    natural(cls, tmp_path)
    model = cls.load(tmp_path / "natural.zip", env=SplitRewardEnv(OBS_DIM, 3))
    recorder = ActionsBeforeTraining()
    model.fine_tune(60, robust=None, exploration_initial_eps=0.0, exploration_final_eps=0.0, callback=recorder)
    assert model.learning_starts == COMMON["learning_starts"]  # an empty buffer: the model's warm-up, collected by itself
    assert len(recorder.taken) >= 20 and recorder.taken[1:] == recorder.greedy_next[:-1]  # no uniform random actions
    with_buffer = cls.load(tmp_path / "natural.zip", env=SplitRewardEnv(OBS_DIM, 3))
    with_buffer.load_replay_buffer(tmp_path / "natural.pkl")
    stored = with_buffer.replay_buffer.size()
    with_buffer.fine_tune(40, robust=AdversarialTraining(PGD(0.05, steps=2)))
    assert with_buffer.learning_starts == 0 and with_buffer.replay_buffer.size() == stored + 40
    if cls is SafeDQN:  # the natural run's safety rewards stay where SafeDQN reads them
        assert with_buffer.replay_buffer.safety_key == "safety_reward"
        assert (with_buffer.replay_buffer.safety_rewards[:stored] <= 0).all()


def test_an_interrupted_fine_tuning_resumes_as_if_never_interrupted(tmp_path):
    def run(interrupt: bool):
        model = SafeDQN("MlpPolicy", make_env(1), **{**COMMON, "learning_starts": 20})
        model.learn(60)
        robust = SARegularizer(0.05, epsilon_schedule=(0.1, 0.7))
        recorder = ScheduleRecorder()
        if not interrupt:
            model.fine_tune(100, robust=robust, exploration_initial_eps=0.3, exploration_final_eps=0.0, callback=recorder)
            return model, recorder.records
        saver = SaveAndStop(43, tmp_path)
        model.fine_tune(100, robust=robust, exploration_initial_eps=0.3, exploration_final_eps=0.0,
                        callback=[ScheduleRecorder(), saver])  # fmt: skip
        loaded = SafeDQN.load(tmp_path / "model.zip", env=make_env(1))
        loaded.load_replay_buffer(tmp_path / "buffer.pkl")
        loaded.learn(100 - loaded.num_timesteps, callback=recorder, reset_num_timesteps=False)
        return loaded, recorder.records

    reference, expected = run(False)
    resumed, records = run(True)
    assert len({state["robust_epsilon"] for state in records.values()}) > 10  # the ramp moves in the resumed part
    for step, state in records.items():
        assert state == expected[step], f"step {step}"
    assert resumed.schedule_state() == reference.schedule_state()


def test_bad_fine_tuning_settings_are_refused_and_leave_the_model_as_it_was(tmp_path):
    natural(SafeDQN, tmp_path, steps=50)
    model = SafeDQN.load(tmp_path / "natural.zip", env=SplitRewardEnv(OBS_DIM, 3))
    steps_before = model.num_timesteps
    with pytest.raises(ValueError, match="exploration_fraction"):
        model.fine_tune(10, robust=None, exploration_fraction=0.0)
    with pytest.raises(ValueError, match="exploration_initial_eps"):
        model.fine_tune(10, robust=None, exploration_initial_eps=1.5)
    with pytest.raises(ValueError, match="total_timesteps"):
        model.fine_tune(0, robust=None)
    with pytest.raises(ValueError, match="learning_starts"):
        model.fine_tune(10, robust=None, learning_starts=-1)
    with pytest.raises(TypeError, match="robust"):
        model.fine_tune(10, robust=0.03)
    with pytest.raises(ValueError, match="target"):
        RobustDQN("MlpPolicy", SplitRewardEnv(OBS_DIM, 3)).fine_tune(10, robust=AdversarialTraining(target="safety"))
    assert model.robust is None and not model.warmup_with_policy and model.num_timesteps == steps_before
    with pytest.raises(ValueError, match="needs an env"):
        SafeDQN.load(tmp_path / "natural.zip").fine_tune(10, robust=None)
    np.testing.assert_equal(model.exploration_fraction, 0.1)
