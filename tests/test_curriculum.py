"""EnvCurriculum: the training env switches at set transitions, between rollouts, and resumes in the right stage."""

import freeflight
import numpy as np
import pytest
from stable_baselines3 import DQN
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

from sb3_safedqn import SafeDQN
from sb3_safedqn.common.curriculum import EnvCurriculum
from tests.envs import SplitRewardEnv

SMALL = dict(learning_starts=20, buffer_size=2000, batch_size=8, train_freq=4, seed=0)


def lengths(length: int, rows: int = 2):
    return lambda: VecMonitor(DummyVecEnv([lambda: SplitRewardEnv(episode_length=length)] * rows))


@pytest.mark.parametrize("cls", [DQN, SafeDQN])
def test_the_env_switches_between_rollouts_at_the_stage_starts(cls):
    curriculum = EnvCurriculum([(0, lengths(10)), (200, lengths(3)), (400, lengths(6))], verbose=1)
    model = cls("MlpPolicy", curriculum.env_at(0), **SMALL)
    first = model.env
    model.learn(300, callback=curriculum)
    assert curriculum.stage == 1 and model.env is not first and model.num_timesteps == 304  # rollouts of 4 x 2 rows
    episodes = [int(info["l"]) for info in model.ep_info_buffer]
    assert 10 in episodes and episodes[-1] == 3
    assert model.replay_buffer.pos == 152  # every transition kept: 304 over 2 rows
    model.learn(200, callback=curriculum, reset_num_timesteps=False)
    assert curriculum.stage == 2 and [int(info["l"]) for info in model.ep_info_buffer][-1] == 6


def test_a_resumed_run_trains_in_its_stage_and_bad_stages_are_refused(tmp_path):
    curriculum = EnvCurriculum([(0, lengths(10)), (100, lengths(3))])
    model = SafeDQN("MlpPolicy", curriculum.env_at(0), **SMALL).learn(160, callback=curriculum)
    model.save(tmp_path / "m")
    resumed = SafeDQN.load(tmp_path / "m", env=lengths(10)())  # the wrong stage's env, as a user may pass
    again = EnvCurriculum([(0, lengths(10)), (100, lengths(3))])
    resumed.learn(40, callback=again, reset_num_timesteps=False)
    assert again.stage == 1 and [int(info["l"]) for info in resumed.ep_info_buffer][-1] == 3
    wrong = EnvCurriculum([(0, lengths(10)), (50, lambda: lengths(10, rows=3)())])
    with pytest.raises(ValueError, match="stage 1's env has 3 rows, the model's replay buffer 2"):
        SafeDQN("MlpPolicy", wrong.env_at(0), **SMALL).learn(100, callback=wrong)
    with pytest.raises(ValueError, match="the first at 0"):
        EnvCurriculum([(10, lengths(3))])
    with pytest.raises(ValueError, match="increasing order"):
        EnvCurriculum([(0, lengths(3)), (50, lengths(4)), (20, lengths(5))])
    with pytest.raises(TypeError, match="must return an SB3 VecEnv"):
        EnvCurriculum([(0, SplitRewardEnv)]).env_at(0)


def test_a_density_curriculum_trades_airspaces_for_aircraft():
    airspaces = freeflight.FreeFlightMultiAgentVecEnv
    stages = [(0, lambda: airspaces(8, 2)), (64, lambda: airspaces(4, 4))]
    curriculum = EnvCurriculum(stages)
    model = SafeDQN("MlpPolicy", curriculum.env_at(0), learning_starts=16, buffer_size=1000, batch_size=8, seed=0)
    model.learn(160, callback=curriculum)
    assert curriculum.stage == 1 and model.env.get_attr("n_aircraft", 0) == [4]
    assert np.isfinite(model.replay_buffer.safety_rewards[: model.replay_buffer.pos]).all()


def test_a_run_loaded_in_its_stage_keeps_that_env_and_switches_are_seeded(tmp_path):
    airspaces = freeflight.FreeFlightMultiAgentVecEnv

    def run():
        curriculum = EnvCurriculum([(0, lambda: VecMonitor(airspaces(4, 2))), (64, lambda: VecMonitor(airspaces(2, 4)))])
        model = SafeDQN("MlpPolicy", curriculum.env_at(0), learning_starts=16, buffer_size=1000, batch_size=8, seed=3)
        return curriculum, model.learn(128, callback=curriculum)

    (curriculum, model), (_, twin) = run(), run()
    stored = slice(0, model.replay_buffer.pos)
    np.testing.assert_array_equal(model.replay_buffer.observations[stored], twin.replay_buffer.observations[stored])
    model.save(tmp_path / "m")
    env = curriculum.env_at(model.num_timesteps)  # the stage's env, as the experiments' runner resumes
    resumed = SafeDQN.load(tmp_path / "m", env=env)
    resumed.learn(32, callback=curriculum, reset_num_timesteps=False)
    assert resumed.env is env and curriculum.stage == 1
