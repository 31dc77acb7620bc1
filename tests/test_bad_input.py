"""The bad-input suite: one table of bad calls to every public constructor and entry point.

Each case is ``(id, call, error, fragment)``: ``call()`` must raise exactly ``error`` (not a
subclass, not a parent) with ``fragment`` in its message, the part that names what is wrong. The
promises this table checks are listed in docs/reliability.md. Cases marked "case N" are
the inputs that once gave an obscure error (docs/reliability.md lists them).
"""

from __future__ import annotations

import pathlib
import zipfile
from collections.abc import Callable
from typing import Any

import freeflight
import gymnasium as gym
import numpy as np
import pytest
import torch as th
from freeflight import FreeFlightEnv, FreeFlightVecEnv
from gymnasium import spaces
from stable_baselines3 import DQN, SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

from sb3_safedqn import RobustDQN, SafeDQN, SafetyRewardError
from sb3_safedqn.attacks import FGSM, PGD, StrategicallyTimed, Uniform, VecAttack
from sb3_safedqn.common.buffers import SafetyDictReplayBuffer, SafetyReplayBuffer
from sb3_safedqn.evaluation import EpisodeRecords, SafetyEvalCallback, cross_seed_statistics, evaluate_safety, summarize
from sb3_safedqn.safedqn.policies import SafeDQNPolicy
from sb3_safedqn.wrappers import CostToSafetyReward, RewardTermsToSplit, SplitReward
from tests.envs import DictSplitRewardEnv, SplitRewardEnv

SMALL = {"buffer_size": 10}
OBS, ACTIONS = SplitRewardEnv().observation_space, SplitRewardEnv().action_space


class Files:
    """Where the cases that need files find them (a folder the module fixture makes)."""

    folder: pathlib.Path


@pytest.fixture(scope="module", autouse=True)
def files(tmp_path_factory):
    Files.folder = tmp_path_factory.mktemp("bad_input")


# ----------------------------------------------------------------------------- small helpers the calls use
def safedqn(env: Any = None, **kwargs: Any) -> SafeDQN:
    return SafeDQN("MlpPolicy", SplitRewardEnv() if env is None else env, **{**SMALL, **kwargs})


def dqn(env: gym.Env | None = None) -> DQN:
    return DQN("MlpPolicy", SplitRewardEnv() if env is None else env, **SMALL)


def vec(make: Callable[[], gym.Env] = SplitRewardEnv) -> DummyVecEnv:
    return DummyVecEnv([make])


def stepped(env: gym.Env, *actions: Any) -> Any:
    """Reset ``env`` with seed 0, then take ``actions``."""
    env.reset(seed=0)
    for action in actions:
        out = env.step(action)
    return out


def vec_stepped(venv: Any, actions: Any) -> Any:
    venv.reset()
    return venv.step(actions)


def learned(env: gym.Env, steps: int = 10) -> SafeDQN:
    return SafeDQN("MlpPolicy", env, learning_starts=5, **SMALL).learn(steps)


def predicted(**kwargs: Any) -> Any:
    return safedqn(**kwargs).predict(np.zeros(4, np.float32), deterministic=True)


def threshold_set_to(spec: Any) -> None:
    safedqn().safety_threshold = spec


def file_with_bytes(name: str, content: bytes) -> pathlib.Path:
    path = Files.folder / name
    path.write_bytes(content)
    return path


def safedqn_file() -> pathlib.Path:
    path = Files.folder / "whole.zip"
    safedqn().save(path)
    return path


def truncated_safedqn_file() -> pathlib.Path:
    path = safedqn_file()
    return file_with_bytes("truncated.zip", path.read_bytes()[: path.stat().st_size // 2])


def safedqn_file_without_parameters() -> pathlib.Path:
    whole, path = safedqn_file(), Files.folder / "no_parameters.zip"
    with zipfile.ZipFile(whole) as source, zipfile.ZipFile(path, "w") as target:
        target.writestr("data", source.read("data"))  # the description alone, without policy.pth
    return path


def dqn_file() -> pathlib.Path:
    path = Files.folder / "dqn.zip"
    dqn().save(path)
    return path


def safedqn_loaded_by_dqn_then_learn() -> None:
    path = Files.folder / "safe.zip"
    learned(SplitRewardEnv(), 20).save(path)
    DQN.load(path, env=SplitRewardEnv()).learn(20, reset_num_timesteps=False)


def dqn_buffer_loaded_into_safedqn() -> None:
    path = Files.folder / "plain.pkl"
    dqn().save_replay_buffer(path)
    safedqn().load_replay_buffer(path)


def buffer_with_another_key_loaded() -> None:
    path = Files.folder / "cost.pkl"
    safedqn(SplitRewardEnv(safety_key="cost"), safety_key="cost").save_replay_buffer(path)
    safedqn().load_replay_buffer(path)


def buffer_add(safety: Any = -0.5, reward: float = 0.0, infos: list[dict[str, Any]] | None = None) -> None:
    buffer = SafetyReplayBuffer(10, OBS, ACTIONS, "cpu")
    obs = np.zeros((1, 4), np.float32)
    buffer.add(obs, obs, np.zeros(1), np.array([reward]), np.zeros(1), [{"safety_reward": safety}] if infos is None else infos)


class InfoEnv(gym.Env):
    """Reward 1.0 and the given info at every step."""

    observation_space = spaces.Box(0, 1, (2,), np.float32)
    action_space = spaces.Discrete(2)

    def __init__(self, info: dict[str, Any]) -> None:
        self.info = info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        return np.zeros(2, np.float32), 1.0, False, False, dict(self.info)


class BoxActionEnv(SplitRewardEnv):
    def __init__(self) -> None:
        super().__init__()
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)


class PositiveSafetyEnv(SplitRewardEnv):
    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward + 0.5, terminated, truncated, {**info, "safety_reward": 0.5}


class NoSafetyKeyEnv(SplitRewardEnv):
    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {k: v for k, v in info.items() if k != "safety_reward"}


class Constant:
    """A predictor that always takes action 0."""

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False) -> Any:
        return 0, state


def waiting_rows() -> Any:
    with pytest.warns(freeflight.multi_agent_vec_env.WaitingRowsWarning):
        return freeflight.FreeFlightMultiAgentVecEnv(2, 3, respawn=False)


def evaluate(env: Any = None, model: Any = None, **kwargs: Any) -> Any:
    return evaluate_safety(Constant() if model is None else model, SplitRewardEnv() if env is None else env, **kwargs)


def attack(venv: Any = None, model: Any = None, perturbation: Any = None, **kwargs: Any) -> VecAttack:
    return VecAttack(vec() if venv is None else venv, dqn() if model is None else model,
                     FGSM(0.1) if perturbation is None else perturbation, **kwargs)  # fmt: skip


def ended_freeflight_stepped() -> None:
    env = FreeFlightEnv(n_routes=3, max_steps=2, action_repeat=1)
    stepped(env, 4, 4, 4)


WEIGHTS = {"collision": -1.0, "speed": 0.5}
TERMS = {"rewards": {"collision": 1.0, "speed": 1.0}}

# ----------------------------------------------------------------------------- the table
CASES: list[tuple[str, Callable[[], Any], type[BaseException], str]] = [
    # --- SafeDQN: its own parameters
    ("safedqn-safety-key-empty", lambda: safedqn(safety_key=""), ValueError, "safety_key must be a non-empty string"),
    ("safedqn-safety-key-int", lambda: safedqn(safety_key=5), ValueError, "safety_key must be a non-empty string, got 5"),
    ("safedqn-threshold-unknown", lambda: safedqn(safety_threshold="avg"), ValueError, "unknown safety_threshold 'avg'"),
    ("safedqn-threshold-margin-negative", lambda: safedqn(safety_threshold="margin:-1"), ValueError,
     "'margin' needs a finite margin >= 0"),
    ("safedqn-threshold-margin-percent-typo", lambda: safedqn(safety_threshold="mean-margin:5%%"), ValueError,
     "'mean-margin' needs a finite margin >= 0"),
    ("safedqn-threshold-margin-nan", lambda: safedqn(safety_threshold="margin:nan"), ValueError, "finite margin"),
    ("safedqn-threshold-quantile-2", lambda: safedqn(safety_threshold="quantile:2"), ValueError, "needs q in [0, 1]"),
    ("safedqn-threshold-quantile-text", lambda: safedqn(safety_threshold="quantile:high"), ValueError,
     "needs q in [0, 1], got 'quantile:high'"),
    ("safedqn-threshold-inf", lambda: safedqn(safety_threshold=float("inf")), ValueError,
     "numeric safety_threshold must be finite"),
    ("safedqn-threshold-bool", lambda: safedqn(safety_threshold=True), ValueError,
     "safety_threshold must be a rule name, a number or a callable; got True"),
    ("safedqn-threshold-list", lambda: safedqn(safety_threshold=[0.1]), ValueError, "got list"),
    ("safedqn-threshold-callable-returns-str (case 4)", lambda: predicted(safety_threshold=lambda q: "low"),
     TypeError, "a callable safety_threshold must return a real number or a tensor"),
    ("safedqn-threshold-callable-wrong-shape", lambda: predicted(safety_threshold=lambda q: th.zeros(5)), ValueError,
     "must return a scalar or one value per observation (shape (1,)), got shape (5,)"),
    ("safedqn-threshold-callable-nan", lambda: predicted(safety_threshold=lambda q: float("nan")), ValueError,
     "returned a non-finite threshold"),
    ("safedqn-threshold-assigned-later", lambda: threshold_set_to("quantile:2"), ValueError, "needs q in [0, 1]"),
    ("safedqn-threshold-in-policy-kwargs", lambda: safedqn(policy_kwargs={"safety_threshold": "mean"}), ValueError,
     "pass safety_threshold to SafeDQN itself, not in policy_kwargs"),
    ("safedqn-bootstrap", lambda: safedqn(bootstrap="both"), ValueError,
     "bootstrap must be one of ('joint', 'independent'), got 'both'"),
    ("safedqn-n-steps", lambda: safedqn(n_steps=0), ValueError, "SafeDQN: n_steps must be an int >= 1, got 0"),
    ("safedqn-n-steps-dict", lambda: SafeDQN("MultiInputPolicy", DictSplitRewardEnv(), n_steps=3, **SMALL), ValueError,
     "n_steps=3 needs a Box observation space"),
    ("safedqn-box-actions-env", lambda: safedqn(BoxActionEnv()), ValueError, "SafeDQN needs a Discrete action space"),
    ("safedqn-box-actions-env-id (case 8)", lambda: safedqn("Pendulum-v1"), ValueError,
     "SafeDQN needs a Discrete action space"),
    ("safedqn-safe-exploration-string", lambda: safedqn(safe_exploration="no"), ValueError,
     "safe_exploration must be a bool (True or False), got 'no'"),
    ("safedqn-replay-buffer-class", lambda: safedqn(replay_buffer_class=ReplayBuffer), ValueError,
     "needs a replay buffer that stores the safety reward"),
    ("safedqn-policy-unknown", lambda: SafeDQN("Foo", SplitRewardEnv()), ValueError, "Policy Foo unknown"),
    ("safedqn-policy-dqn", lambda: SafeDQN(DQN.policy_aliases["MlpPolicy"], SplitRewardEnv()), ValueError,
     "SafeDQN needs a SafeDQNPolicy"),
    # --- SafeDQN: DQN's parameters, which SB3 takes unchecked
    ("safedqn-learning-rate-negative", lambda: safedqn(learning_rate=-1.0), ValueError,
     "learning_rate must be a finite number >= 0 (or a schedule), got -1.0"),
    ("safedqn-learning-rate-inf", lambda: safedqn(learning_rate=float("inf")), ValueError, "learning_rate must be a finite"),
    ("safedqn-exploration-final-eps", lambda: safedqn(exploration_final_eps=-0.1), ValueError,
     "exploration_final_eps is a probability and must lie in [0, 1]"),
    ("safedqn-exploration-initial-eps", lambda: safedqn(exploration_initial_eps=1.5), ValueError,
     "exploration_initial_eps is a probability"),
    ("safedqn-exploration-fraction", lambda: safedqn(exploration_fraction=2), ValueError,
     "exploration_fraction is a probability"),
    ("safedqn-gamma", lambda: safedqn(gamma=1.5), ValueError, "gamma must be a finite number >= 0 and <= 1"),
    ("safedqn-tau", lambda: safedqn(tau=1.5), ValueError, "tau must be a finite number >= 0 and <= 1"),
    ("safedqn-max-grad-norm", lambda: safedqn(max_grad_norm=-1), ValueError, "max_grad_norm must be a number > 0"),
    ("safedqn-buffer-size", lambda: safedqn(buffer_size=0), ValueError, "buffer_size must be an int >= 1, got 0"),
    ("safedqn-batch-size", lambda: safedqn(batch_size=0), ValueError, "batch_size must be an int >= 1, got 0"),
    ("safedqn-batch-size-float", lambda: safedqn(batch_size=32.0), ValueError, "batch_size must be an int >= 1, got 32.0"),
    ("safedqn-learning-starts", lambda: safedqn(learning_starts=-5), ValueError, "learning_starts must be an int >= 0"),
    ("safedqn-target-update-interval", lambda: safedqn(target_update_interval=0), ValueError,
     "target_update_interval must be an int >= 1"),
    # --- SafeDQN: learn, predict, explain
    ("safedqn-learn-string", lambda: safedqn().learn("100"), ValueError, "total_timesteps must be an int, got '100'"),
    ("safedqn-learn-float", lambda: safedqn().learn(100.5), ValueError, "total_timesteps must be an int, got 100.5"),
    ("safedqn-learn-missing-safety-key", lambda: learned(NoSafetyKeyEnv()), SafetyRewardError,
     "info of env 0 has no safety reward under 'safety_reward'"),
    ("safedqn-learn-positive-safety (case 11)", lambda: learned(PositiveSafetyEnv()), SafetyRewardError,
     "but the safety part of the reward must be <= 0"),
    ("safedqn-predict-shape", lambda: safedqn().predict(np.zeros(5, np.float32)), ValueError,
     "Unexpected observation shape (5,)"),
    ("safedqn-explain-temperature", lambda: safedqn().explain(np.zeros(4, np.float32), temperature=0), ValueError,
     "temperature must be a finite number > 0"),
    # --- SafeDQN: files
    ("safedqn-load-not-a-zip", lambda: SafeDQN.load(file_with_bytes("junk.zip", b"not a zip archive")), ValueError,
     "wasn't a zip-file"),
    ("safedqn-load-truncated-zip", lambda: SafeDQN.load(truncated_safedqn_file()), ValueError, "wasn't a zip-file"),
    ("safedqn-load-zip-without-parameters", lambda: SafeDQN.load(safedqn_file_without_parameters()), ValueError,
     "is not a complete saved model: it lacks ['policy.pth']"),
    ("safedqn-load-missing-file", lambda: SafeDQN.load(Files.folder / "nowhere.zip"), FileNotFoundError,
     "No such file or directory"),
    ("safedqn-load-a-dqn-file (case 9)", lambda: SafeDQN.load(dqn_file()), ValueError,
     "does not hold a SafeDQN model"),
    ("safedqn-load-bad-threshold", lambda: SafeDQN.load(safedqn_file(), safety_threshold="biggest"), ValueError,
     "unknown safety_threshold 'biggest'"),
    ("dqn-load-of-safedqn-then-learn (case 10)", safedqn_loaded_by_dqn_then_learn, TypeError,
     "a SafeQNetwork cannot be trained through forward()"),
    ("safedqn-load-replay-buffer-of-dqn (case 1)", dqn_buffer_loaded_into_safedqn, ValueError,
     "holds no safety rewards"),
    ("safedqn-load-replay-buffer-other-key", buffer_with_another_key_loaded, ValueError,
     "stored info['cost'], but this model reads info['safety_reward']"),
    # --- the policies (policy_kwargs)
    ("policy-dueling-aggregation", lambda: safedqn(policy_kwargs={"dueling_aggregation": "sum"}), ValueError,
     "dueling_aggregation must be one of ('mean', 'max'), got 'sum'"),
    ("policy-safety-head-init", lambda: safedqn(policy_kwargs={"safety_head_init": "ones"}), ValueError,
     "safety_head_init must be one of ('auto', 'zeros', 'uniform'), got 'ones'"),
    ("policy-net-arch-zero", lambda: safedqn(policy_kwargs={"net_arch": [64, 0]}), ValueError,
     "net_arch must be a list of positive layer sizes, got [64, 0]"),
    ("policy-net-arch-string", lambda: safedqn(policy_kwargs={"net_arch": "64"}), ValueError, "net_arch must be a list"),
    ("policy-net-arch-bool", lambda: safedqn(policy_kwargs={"net_arch": [True]}), ValueError, "got [True]"),
    ("policy-net-arch-dict", lambda: safedqn(policy_kwargs={"net_arch": {"pi": [64]}}), ValueError, "net_arch must be a list"),
    ("policy-residual-string", lambda: safedqn(policy_kwargs={"residual": "no"}), ValueError, "residual must be a bool"),
    ("policy-shared-trunk-string", lambda: safedqn(policy_kwargs={"shared_trunk": "yes"}), ValueError,
     "shared_trunk must be a bool"),
    ("policy-fused-int", lambda: safedqn(policy_kwargs={"fused": 2}), ValueError, "fused must be a bool"),
    ("policy-unknown-kwarg", lambda: safedqn(policy_kwargs={"dueling": True}), TypeError,
     "unexpected keyword argument 'dueling'"),
    ("policy-box-actions", lambda: SafeDQNPolicy(OBS, spaces.Box(-1, 1, (2,)), lambda _: 1e-3), ValueError,
     "SafeDQNPolicy needs a Discrete action space"),
    # --- the buffers
    ("buffer-safety-key-empty", lambda: SafetyReplayBuffer(10, OBS, ACTIONS, safety_key=""), ValueError,
     "safety_key must be a non-empty string"),
    ("buffer-size-zero", lambda: SafetyReplayBuffer(0, OBS, ACTIONS), ValueError, "buffer_size must be an int >= 1, got 0"),
    ("dict-buffer-safety-key-int", lambda: SafetyDictReplayBuffer(10, DictSplitRewardEnv().observation_space, ACTIONS,
                                                                  safety_key=3), ValueError, "safety_key must be"),
    ("buffer-add-missing-key", lambda: buffer_add(infos=[{"cost": 1.0}]), SafetyRewardError,
     "info of env 0 has no safety reward under 'safety_reward'; keys present: ['cost']"),
    ("buffer-add-infos-count", lambda: buffer_add(infos=[]), SafetyRewardError, "expected one info dict per env (1), got 0"),
    ("buffer-add-string", lambda: buffer_add(safety="-1"), SafetyRewardError, "must be a finite real number, got '-1'"),
    ("buffer-add-nan", lambda: buffer_add(safety=float("nan")), SafetyRewardError, "must be a finite real number, got nan"),
    ("buffer-add-bool", lambda: buffer_add(safety=False), SafetyRewardError, "must be a finite real number, got False"),
    ("buffer-add-positive", lambda: buffer_add(safety=0.5), SafetyRewardError,
     "is 0.5, but the safety part of the reward must be <= 0"),
    ("buffer-add-beyond-float32 (case 2)", lambda: buffer_add(safety=-1e39, reward=-1e39), SafetyRewardError,
     "beyond float32's finite range"),
    ("buffer-add-reward-beyond-float32 (case 2)", lambda: buffer_add(safety=0.0, reward=1e39), ValueError,
     "the reward of env 0 is 1e+39; the replay buffer stores rewards as float32"),
    ("buffer-add-goal-part-beyond-float32", lambda: buffer_add(safety=-3e38, reward=3e38), ValueError,
     "the goal part of the reward of env 0"),
    # --- the reward adapters
    ("cost-weight-zero", lambda: CostToSafetyReward(InfoEnv({}), cost_weight=0.0), ValueError,
     "cost_weight must be a finite number > 0, got 0.0"),
    ("cost-weight-string", lambda: CostToSafetyReward(InfoEnv({}), cost_weight="1"), ValueError, "cost_weight must be"),
    ("cost-key-empty", lambda: CostToSafetyReward(InfoEnv({}), cost_key=""), ValueError,
     "cost_key must be a non-empty string (an info key), got ''"),
    ("cost-safety-key-int", lambda: CostToSafetyReward(InfoEnv({}), safety_key=5), ValueError,
     "safety_key must be a non-empty"),
    ("cost-not-an-env", lambda: CostToSafetyReward("CartPole-v1"), TypeError, "Expected env to be a `gymnasium.Env`"),
    ("cost-step-missing", lambda: stepped(CostToSafetyReward(InfoEnv({"price": 1})), 0), SafetyRewardError,
     "info has no cost under 'cost'; keys present: ['price']"),
    ("cost-step-negative", lambda: stepped(CostToSafetyReward(InfoEnv({"cost": -1.0})), 0), SafetyRewardError,
     "info['cost'] is a cost and must be >= 0, got -1.0"),
    ("cost-step-nan", lambda: stepped(CostToSafetyReward(InfoEnv({"cost": float("nan")})), 0), SafetyRewardError,
     "info['cost'] must be a finite real number, got nan"),
    ("terms-weights-list", lambda: RewardTermsToSplit(InfoEnv(TERMS), weights=["collision"], safety_terms=["collision"]),
     ValueError, "weights must be a dict of reward term names to weights"),
    ("terms-weights-empty", lambda: RewardTermsToSplit(InfoEnv(TERMS), weights={}, safety_terms=["collision"]), ValueError,
     "weights must name at least one reward term"),
    ("terms-weight-nan", lambda: RewardTermsToSplit(InfoEnv(TERMS), weights={"collision": float("nan")},
                                                    safety_terms=["collision"]), ValueError,
     "weight of term 'collision' must be a finite number, got nan"),
    ("terms-safety-terms-string", lambda: RewardTermsToSplit(InfoEnv(TERMS), WEIGHTS, safety_terms="collision"), ValueError,
     "safety_terms must be a list of term names (a string is one name: ['collision'])"),
    ("terms-safety-term-unweighted", lambda: RewardTermsToSplit(InfoEnv(TERMS), WEIGHTS, safety_terms=["crash"]), ValueError,
     "safety_terms ['crash'] have no weight; weighted terms: ['collision', 'speed']"),
    ("terms-safety-terms-empty", lambda: RewardTermsToSplit(InfoEnv(TERMS), WEIGHTS, safety_terms=[]), ValueError,
     "safety_terms must name at least one weighted term"),
    ("terms-key-empty", lambda: RewardTermsToSplit(InfoEnv(TERMS), WEIGHTS, ["collision"], terms_key=""), ValueError,
     "terms_key must be a non-empty string"),
    ("terms-step-no-dict", lambda: stepped(RewardTermsToSplit(InfoEnv({"rewards": 1.0}), WEIGHTS, ["collision"]), 0),
     SafetyRewardError, "info['rewards'] must be a dict of reward terms"),
    ("terms-step-missing-term", lambda: stepped(RewardTermsToSplit(InfoEnv({"rewards": {"speed": 1.0}}), WEIGHTS,
                                                                   ["collision"]), 0), SafetyRewardError,
     "reward term 'collision' missing from info['rewards']; terms present: ['speed']"),
    ("terms-step-positive-safety", lambda: stepped(RewardTermsToSplit(InfoEnv(TERMS), {"collision": 1.0, "speed": 0.5},
                                                                      ["collision"]), 0), SafetyRewardError,
     "the safety part (the weighted sum of the terms ['collision']) is 1.0, but the safety part of the reward must be <= 0"),
    ("split-fn-not-callable", lambda: SplitReward(InfoEnv({}), safety_fn=-0.5), ValueError, "safety_fn must be callable"),
    ("split-add-to-reward-string", lambda: SplitReward(InfoEnv({}), lambda *a: 0.0, add_to_reward="no"), ValueError,
     "add_to_reward must be a bool"),
    ("split-safety-key-empty", lambda: SplitReward(InfoEnv({}), lambda *a: 0.0, safety_key=""), ValueError,
     "safety_key must be a non-empty string"),
    ("split-step-nan", lambda: stepped(SplitReward(InfoEnv({}), lambda *a: float("nan")), 0), SafetyRewardError,
     "safety_fn's result must be a finite real number, got nan"),
    ("split-step-positive", lambda: stepped(SplitReward(InfoEnv({}), lambda *a: 0.25), 0), SafetyRewardError,
     "safety_fn's result is 0.25, but the safety part of the reward must be <= 0"),
    # --- the perturbations
    ("fgsm-epsilon-negative", lambda: FGSM(-0.1), ValueError,
     "epsilon must be a finite number >= 0 (an l-inf budget), got -0.1"),
    ("fgsm-epsilon-nan", lambda: FGSM(float("nan")), ValueError, "epsilon must be a finite number >= 0"),
    ("fgsm-epsilon-inf", lambda: FGSM(float("inf")), ValueError, "epsilon must be a finite number >= 0"),
    ("fgsm-epsilon-string", lambda: FGSM("0.1"), ValueError,
     "epsilon must be a finite number >= 0 (an l-inf budget), got '0.1'"),
    ("fgsm-epsilon-bool", lambda: FGSM(True), ValueError, "got True"),
    ("fgsm-norm", lambda: FGSM(0.1, norm="l2"), TypeError, "unexpected keyword argument 'norm'"),  # l-inf only
    ("fgsm-targeted-string", lambda: FGSM(0.1, targeted="no"), ValueError, "targeted must be a bool"),
    ("pgd-epsilon-nan", lambda: PGD(float("nan")), ValueError, "epsilon must be a finite number >= 0"),
    ("pgd-steps-zero", lambda: PGD(0.1, steps=0), ValueError, "steps must be an int >= 1, got 0"),
    ("pgd-steps-float", lambda: PGD(0.1, steps=2.5), ValueError, "steps must be an int >= 1, got 2.5"),
    ("pgd-step-size-negative", lambda: PGD(0.1, step_size=-1.0), ValueError, "step_size must be a finite number > 0"),
    ("pgd-step-size-nan", lambda: PGD(0.1, step_size=float("nan")), ValueError, "step_size must be a finite number > 0"),
    ("pgd-restarts-zero", lambda: PGD(0.1, restarts=0), ValueError, "restarts must be an int >= 1, got 0"),
    ("pgd-restarts-without-random-start", lambda: PGD(0.1, restarts=3, random_start=False), ValueError,
     "PGD restarts=3 needs random_start=True"),
    ("pgd-random-start-string", lambda: PGD(0.1, random_start="no"), ValueError, "random_start must be a bool"),
    ("pgd-norm", lambda: PGD(0.1, norm=2), TypeError, "unexpected keyword argument 'norm'"),
    # --- the timings
    ("uniform-above-one", lambda: Uniform(1.5), ValueError, "frequency must be a finite number >= 0 and <= 1 (a probability)"),
    ("uniform-negative", lambda: Uniform(-0.1), ValueError, "frequency must be a finite number >= 0 and <= 1"),
    ("uniform-nan", lambda: Uniform(np.float64("nan")), ValueError, "frequency must be a finite number"),
    ("uniform-string", lambda: Uniform("0.5"), ValueError, "got '0.5'"),
    ("strategic-beta-above-one", lambda: StrategicallyTimed(2), ValueError,
     "beta must be a finite number >= 0 and <= 1 (a difference of probabilities), got 2"),
    ("strategic-beta-negative", lambda: StrategicallyTimed(-0.1), ValueError, "beta must be a finite number >= 0"),
    ("strategic-temperature-zero", lambda: StrategicallyTimed(0.1, temperature=0), ValueError,
     "temperature must be a finite number > 0"),
    ("strategic-groups-int", lambda: StrategicallyTimed(0.1, action_groups=5), ValueError,
     "action_groups must be a non-empty list of non-empty groups of action indices (ints), got 5"),
    ("strategic-groups-empty-group", lambda: StrategicallyTimed(0.1, action_groups=[[0], []]), ValueError,
     "action_groups must be a non-empty list of non-empty groups"),
    ("strategic-groups-float", lambda: StrategicallyTimed(0.1, action_groups=[[0, 1.5]]), ValueError, "got [[0, 1.5]]"),
    ("strategic-groups-bool", lambda: StrategicallyTimed(0.1, action_groups=[[True]]), ValueError, "got [[True]]"),
    ("strategic-groups-string", lambda: StrategicallyTimed(0.1, action_groups="01"), ValueError, "got '01'"),
    ("strategic-groups-outside-the-model (case 5)",
     lambda: attack(timing=StrategicallyTimed(0.1, action_groups=[[0, 99]])), ValueError,
     "action_groups [[0, 99]] name actions [99], outside the model's Discrete(3) (indices 0..2)"),
    # --- VecAttack
    ("attack-gym-env (case 7)", lambda: attack(venv=gym.make("CartPole-v1"), model=dqn(gym.make("CartPole-v1"))),
     TypeError, "TimeLimit. Make one from a Gymnasium env with DummyVecEnv([lambda: env])"),
    ("attack-target-safety-of-dqn", lambda: attack(target="safety"), ValueError,
     "target 'safety' is not available for DQN; its targets: ['total']"),
    ("attack-target-unknown-of-safedqn", lambda: attack(model=safedqn(), target="danger"), ValueError,
     "target 'danger' is not available for SafeDQN; its targets: ['goal', 'safety', 'total']"),
    ("attack-label", lambda: attack(label="worst"), ValueError,
     "label must be one of ('model', 'scores', 'safety'), got 'worst'"),
    ("attack-label-safety-without-a-safety-head", lambda: attack(label="safety"), ValueError,
     "label 'safety' needs a model with a safety head such as SafeDQN, got DQN"),
    ("attack-perturbation", lambda: attack(perturbation="fgsm"), TypeError, "perturbation must be an FGSM or PGD instance"),
    ("attack-timing", lambda: attack(timing=0.5), TypeError,
     "timing must be Always(), Uniform(f) or StrategicallyTimed(beta)"),
    ("attack-seed-negative", lambda: attack(seed=-1), ValueError, "seed must be an int >= 0, got -1"),
    ("attack-seed-float", lambda: attack(seed=1.5), ValueError, "seed must be an int >= 0, got 1.5"),
    ("attack-continuous-model", lambda: attack(venv=vec(lambda: gym.make("Pendulum-v1")),
                                               model=SAC("MlpPolicy", gym.make("Pendulum-v1"), buffer_size=10)),
     TypeError, "the attacks need a Discrete action space"),
    ("attack-not-a-model", lambda: attack(model="dqn"), TypeError, "str has action space None"),
    ("attack-observation-shape", lambda: attack(venv=vec(lambda: SplitRewardEnv(obs_dim=5))), ValueError,
     "the model expects observations of shape (4,), the env gives (5,)"),
    ("attack-action-space", lambda: attack(venv=vec(lambda: SplitRewardEnv(n_actions=5))), ValueError,
     "the model acts in Discrete(3), the env takes Discrete(5)"),
    ("attack-dict-observations", lambda: attack(venv=vec(DictSplitRewardEnv)), TypeError,
     "VecAttack perturbs Box observations"),
    # --- evaluation
    ("evaluate-model-without-predict", lambda: evaluate(model=object(), seeds=[0]), TypeError,
     "model must have SB3's predict(observation, ...), got object"),
    ("evaluate-env-id", lambda: evaluate(env="CartPole-v1", seeds=[0]), TypeError,
     "env must be a Gymnasium env or an SB3 VecEnv, got str"),
    ("evaluate-n-bootstrap-negative", lambda: evaluate(seeds=[0], n_bootstrap=-1), ValueError,
     "n_bootstrap must be an int >= 0, got -1"),
    ("evaluate-n-bootstrap-float", lambda: evaluate(seeds=[0], n_bootstrap=1.5), ValueError, "n_bootstrap must be an int"),
    ("evaluate-deterministic-string", lambda: evaluate(seeds=[0], deterministic="no"), ValueError,
     "deterministic must be a bool (True or False), got 'no'"),
    ("safedqn-learn-on-waiting-rows", lambda: SafeDQN("MlpPolicy", VecMonitor(waiting_rows()), **SMALL).learn(10), ValueError,
     "SafeDQN cannot learn on this env: FreeFlightMultiAgentVecEnv(respawn=False) plays each airspace's scenario out"),
    ("robustdqn-learn-on-waiting-rows", lambda: RobustDQN("MlpPolicy", waiting_rows(), **SMALL).learn(10), ValueError,
     "RobustDQN cannot learn on this env"),
    ("evaluate-ci-seed", lambda: evaluate(seeds=[0], ci_seed=-1), ValueError, "ci_seed must be an int >= 0"),
    ("evaluate-key-empty", lambda: evaluate(seeds=[0], collision_key=""), ValueError,
     "collision_key must be an info key (a non-empty str) or None, got ''"),
    ("evaluate-key-int", lambda: evaluate(seeds=[0], success_key=5), ValueError, "success_key must be an info key"),
    ("evaluate-key-not-reported", lambda: evaluate(seeds=[0], conflict_key="crash"), KeyError,
     "the env's info has no 'crash' (conflict_key)"),
    ("evaluate-safety-key-not-a-number", lambda: evaluate(env=InfoEnv({"safety_reward": "high", "is_collision": False}),
                                                          seeds=[0], conflict_key=None, safety_key="safety_reward"),
     SafetyRewardError, "info['safety_reward'] must be a finite real number, got 'high'"),
    ("evaluate-two-plans", lambda: evaluate(n_episodes=2, seeds=[1]), ValueError,
     "pass exactly one of n_episodes, seeds or scenarios"),
    ("evaluate-no-plan", lambda: evaluate(), ValueError, "pass exactly one of n_episodes, seeds or scenarios"),
    ("evaluate-n-episodes-zero", lambda: evaluate(n_episodes=0), ValueError, "n_episodes must be an int >= 1, got 0"),
    ("evaluate-seeds-empty", lambda: evaluate(seeds=[]), ValueError, "no episodes to evaluate"),
    ("evaluate-seed-float", lambda: evaluate(seeds=[0.5]), ValueError, "a seed must be an int, got 0.5"),
    ("evaluate-seeds-int", lambda: evaluate(seeds=5), TypeError, "seeds must be a sequence of ints, got int: 5"),
    ("evaluate-scenarios-not-pairs", lambda: evaluate(scenarios=[0, 1]), TypeError,
     "a scenario must be a (seed, options) pair, got 0"),
    ("evaluate-scenario-options-list", lambda: evaluate(scenarios=[(0, [3])]), TypeError,
     "a scenario's options must be a dict of reset options or None, got list"),
    ("evaluate-options-list", lambda: evaluate(seeds=[0], options=[1]), TypeError,
     "options must be a dict of reset options or None, got list"),
    ("evaluate-options-with-scenarios", lambda: evaluate(scenarios=[(0, None)], options={"n_routes": 3}), ValueError,
     "options go inside scenarios as (seed, options) pairs"),
    ("evaluate-max-episode-steps", lambda: evaluate(seeds=[0], max_episode_steps=0), ValueError,
     "max_episode_steps must be an int >= 1, got 0"),
    ("evaluate-episode-never-ends", lambda: evaluate(env=InfoEnv({}), seeds=[0], max_episode_steps=5, conflict_key=None),
     RuntimeError,
     "did not end after 5 decisions (max_episode_steps)"),
    ("callback-eval-freq", lambda: SafetyEvalCallback(SplitRewardEnv(), seeds=[0], eval_freq=0), ValueError,
     "eval_freq must be an int >= 1"),
    ("callback-best-metric", lambda: SafetyEvalCallback(SplitRewardEnv(), seeds=[0], best_metric="score"), ValueError,
     "best_metric must be one of"),
    ("callback-plan", lambda: SafetyEvalCallback(SplitRewardEnv()), ValueError, "pass exactly one of n_episodes"),
    ("summarize-no-episodes", lambda: summarize(EpisodeRecords()), ValueError, "no episodes were recorded"),
    ("cross-seed-confidence", lambda: cross_seed_statistics({"a": {"x": [1.0]}}, ["x"], confidence=1.5), ValueError,
     "confidence must be a finite number > 0 and < 1"),
    ("cross-seed-metrics-string", lambda: cross_seed_statistics({"a": {"x": [1.0]}}, "x"), ValueError,
     "metrics must be a non-empty list of metric names"),
    # --- freeflight.paired_scenarios
    ("paired-n-zero", lambda: freeflight.paired_scenarios(0, 10), ValueError,
     "n must be an int >= 1 (the number of scenarios)"),
    ("paired-n-negative", lambda: freeflight.paired_scenarios(-1, 10), ValueError, "n must be an int >= 1"),
    ("paired-n-float", lambda: freeflight.paired_scenarios(2.5, 10), ValueError,
     "n must be an int >= 1 (the number of scenarios), got 2.5"),
    ("paired-n-routes-zero", lambda: freeflight.paired_scenarios(3, 0), ValueError, "n_routes must lie within 1..25, got 0"),
    ("paired-n-routes-26", lambda: freeflight.paired_scenarios(3, 26), ValueError, "n_routes must lie within 1..25, got 26"),
    ("paired-n-routes-range", lambda: freeflight.paired_scenarios(3, (3, 5)), ValueError,
     "n_routes must be one int (the route count of every scenario), got the range (3, 5)"),
    ("paired-base-seed-negative", lambda: freeflight.paired_scenarios(3, 5, base_seed=-1), ValueError,
     "base_seed must be an int >= 0"),
    # --- FreeFlightEnv
    ("env-n-routes-zero", lambda: FreeFlightEnv(n_routes=0), ValueError, "n_routes must lie within 1..25, got 0"),
    ("env-n-routes-26", lambda: FreeFlightEnv(n_routes=26), ValueError, "n_routes must lie within 1..25"),
    ("env-n-routes-reversed", lambda: FreeFlightEnv(n_routes=(5, 3)), ValueError,
     "n_routes range must have low <= high, got (5, 3)"),
    ("env-n-routes-float", lambda: FreeFlightEnv(n_routes=2.5), ValueError,
     "n_routes must be an int or a (low, high) pair of ints within 1..25, got 2.5"),
    ("env-k-neighbors-zero", lambda: FreeFlightEnv(k_neighbors=0), ValueError, "k_neighbors must be an int >= 1, got 0"),
    ("env-k-neighbors-float", lambda: FreeFlightEnv(k_neighbors=2.0), ValueError, "k_neighbors must be an int >= 1, got 2.0"),
    ("env-observation", lambda: FreeFlightEnv(observation="image"), ValueError,
     "observation must be one of ('knn', 'global'), got 'image'"),
    ("env-global-with-range", lambda: FreeFlightEnv(observation="global", n_routes=(3, 25)), ValueError,
     "observation='global' lists every intruder, so it needs a fixed int n_routes"),
    ("env-action-repeat", lambda: FreeFlightEnv(action_repeat=0), ValueError, "action_repeat must be an int >= 1"),
    ("env-max-steps", lambda: FreeFlightEnv(max_steps=-1), ValueError, "max_steps must be an int >= 1"),
    ("env-noise-negative", lambda: FreeFlightEnv(noise=-1.0), ValueError, "noise must be a finite scale >= 0"),
    ("env-noise-nan", lambda: FreeFlightEnv(noise=float("nan")), ValueError, "noise must be a finite scale >= 0"),
    ("env-collision-penalty-positive", lambda: FreeFlightEnv(collision_penalty=1.0), ValueError,
     "collision_penalty is a safety reward and must be <= 0 (the reward-split protocol), got 1.0"),
    ("env-conflict-penalty-positive", lambda: FreeFlightEnv(conflict_penalty=0.5), ValueError,
     "conflict_penalty is a safety reward and must be <= 0"),
    ("env-goal-reward-nan", lambda: FreeFlightEnv(goal_reward=float("nan")), ValueError,
     "goal_reward must be a finite number (int or float, not bool), got nan"),
    ("env-step-penalty-bool", lambda: FreeFlightEnv(step_penalty=True), ValueError, "step_penalty must be a finite number"),
    ("env-progress-reward-inf", lambda: FreeFlightEnv(progress_reward=float("inf")), ValueError,
     "progress_reward must be a finite number"),
    ("env-route-seed-float", lambda: FreeFlightEnv(route_seed=1.5), ValueError, "route_seed must be an int, got 1.5"),
    ("env-relative-positions-string", lambda: FreeFlightEnv(relative_positions="no"), ValueError,
     "relative_positions must be a bool, got 'no'"),
    ("env-random-routes-int", lambda: FreeFlightEnv(random_routes=1), ValueError, "random_routes must be a bool, got 1"),
    ("env-render-mode", lambda: FreeFlightEnv(render_mode="ascii"), ValueError,
     "render_mode must be None or one of ['human', 'rgb_array'], got 'ascii'"),
    ("env-unknown-setting", lambda: FreeFlightEnv(n_route=3), TypeError, "unexpected keyword argument 'n_route'"),
    ("env-step-before-reset", lambda: FreeFlightEnv().step(0), RuntimeError, "call reset() before step()"),
    ("env-step-after-the-end", ended_freeflight_stepped, RuntimeError,
     "the episode has ended (terminated or truncated); call reset() before step()"),
    ("env-state-before-reset", lambda: FreeFlightEnv().ownship_state, AttributeError,
     "ownship_state is the state of an episode; call reset() first"),
    ("env-action-9", lambda: stepped(FreeFlightEnv(), 9), ValueError, "action must lie in Discrete(9) (0..8), got 9"),
    ("env-action-negative", lambda: stepped(FreeFlightEnv(), -1), ValueError, "action must lie in Discrete(9) (0..8), got -1"),
    ("env-action-float", lambda: stepped(FreeFlightEnv(), 1.0), ValueError,
     "action must be an int in Discrete(9) (0..8), got 1.0"),
    ("env-action-string", lambda: stepped(FreeFlightEnv(), "a"), ValueError, "action must be an int in Discrete(9)"),
    ("env-action-array", lambda: stepped(FreeFlightEnv(), np.array([1, 2])), ValueError,
     "action must be an int in Discrete(9)"),
    ("env-reset-option-unknown", lambda: FreeFlightEnv().reset(seed=0, options={"nroutes": 3}), ValueError,
     "unknown reset option(s) ['nroutes']"),
    ("env-reset-option-n-routes", lambda: FreeFlightEnv().reset(seed=0, options={"n_routes": 30}), ValueError,
     "options['n_routes'] must lie within 1..25, got 30"),
    ("env-reset-seed-negative", lambda: FreeFlightEnv().reset(seed=-1), gym.error.Error,
     "Seed must be greater or equal to zero"),
    # --- FreeFlightVecEnv
    ("vec-n-envs-zero", lambda: FreeFlightVecEnv(0), ValueError, "n_envs must be an int >= 1, got 0"),
    ("vec-n-envs-bool", lambda: FreeFlightVecEnv(True), ValueError, "n_envs must be an int >= 1, got True"),
    ("vec-n-envs-float", lambda: FreeFlightVecEnv(2.0), ValueError, "n_envs must be an int >= 1, got 2.0"),
    ("vec-unknown-setting", lambda: FreeFlightVecEnv(2, n_route=3), TypeError, "unknown FreeFlight setting(s) ['n_route']"),
    ("vec-n-routes", lambda: FreeFlightVecEnv(2, n_routes=30), ValueError, "n_routes must lie within 1..25"),
    ("vec-k-neighbors", lambda: FreeFlightVecEnv(2, k_neighbors=0), ValueError, "k_neighbors must be an int >= 1"),
    ("vec-goal-reward-nan", lambda: FreeFlightVecEnv(2, goal_reward=float("nan")), ValueError, "goal_reward must be a finite"),
    ("vec-collision-penalty-positive", lambda: FreeFlightVecEnv(2, collision_penalty=0.1), ValueError,
     "collision_penalty is a safety reward and must be <= 0"),
    ("vec-render-mode", lambda: FreeFlightVecEnv(2, render_mode="rgb_array"), ValueError, "FreeFlightVecEnv does not render"),
    ("vec-step-before-reset", lambda: FreeFlightVecEnv(2).step(np.zeros(2, np.int64)), RuntimeError,
     "call reset() before step()"),
    ("vec-actions-outside", lambda: vec_stepped(FreeFlightVecEnv(2), np.full(2, 9)), ValueError,
     "actions must lie in Discrete(9) (0..8); got [9, 9]"),
    ("vec-actions-count", lambda: vec_stepped(FreeFlightVecEnv(3), np.array([0, 1])), ValueError,
     "actions must be 3 ints in Discrete(9), got shape (2,)"),
    ("vec-actions-float", lambda: vec_stepped(FreeFlightVecEnv(2), np.array([0.5, 1.0])), ValueError,
     "got shape (2,) and dtype float64"),
    ("vec-state-before-reset (case 12)", lambda: FreeFlightVecEnv(2).get_attr("ownship_state"), AttributeError,
     "'ownship_state' is the state of an episode; call reset() first"),
    ("vec-get-attr-unknown", lambda: FreeFlightVecEnv(2).get_attr("wind"), AttributeError,
     "FreeFlightVecEnv.get_attr has no 'wind'"),
    ("vec-get-attr-index", lambda: FreeFlightVecEnv(2).get_attr("max_steps", indices=5), IndexError,
     "env index 5 is out of range for 2 envs"),
    ("vec-set-attr", lambda: FreeFlightVecEnv(2).set_attr("noise", 0.0), AttributeError, "settings are fixed at construction"),
    ("vec-env-method", lambda: FreeFlightVecEnv(2).env_method("action_masks"), AttributeError,
     "no per-env Env objects to call 'action_masks' on"),
    ("vec-queue-seed-float", lambda: FreeFlightVecEnv(2).queue_scenarios([(0.5, None)]), ValueError,
     "a scenario's seed must be an int >= 0 or None, got 0.5"),
    ("vec-queue-not-pairs", lambda: FreeFlightVecEnv(2).queue_scenarios([0, 1]), TypeError,
     "a scenario must be a (seed, options) pair, got 0"),
    ("vec-queue-options-list", lambda: FreeFlightVecEnv(2).queue_scenarios([(0, [3])]), TypeError,
     "a scenario's options must be a dict or None"),
    ("vec-queue-tags", lambda: FreeFlightVecEnv(2).queue_scenarios([(0, None), (1, None)], tags=["a"]), ValueError,
     "got 1 tags for 2 scenarios"),
    ("vec-queued-option-n-routes", lambda: (lambda v: (v.queue_scenarios([(0, {"n_routes": 0})]), v.reset()))(
        FreeFlightVecEnv(2)), ValueError, "options['n_routes'] must lie within 1..25, got 0"),
]  # fmt: skip


@pytest.mark.parametrize("call, error, fragment", [pytest.param(c, e, f, id=i) for i, c, e, f in CASES])
def test_bad_input_raises_a_clear_error(call, error, fragment):
    with pytest.raises(BaseException) as raised:
        call()
    # The documented type exactly: a private subclass (its name starts with "_") counts as its public base.
    public = next(cls for cls in type(raised.value).__mro__ if not cls.__name__.startswith("_"))
    assert public is error, f"raised {type(raised.value).__name__}: {raised.value}"
    message = raised.value.args[0] if isinstance(raised.value, KeyError) else str(raised.value)
    assert fragment in message, message


def test_the_case_ids_are_unique():
    ids = [case[0] for case in CASES]
    assert len(ids) == len(set(ids))


def test_a_refused_queue_queues_nothing():
    venv = FreeFlightVecEnv(2)
    with pytest.raises(ValueError, match="seed"):
        venv.queue_scenarios([(0, None), (-1, None)])
    assert venv.queued == 0


def test_a_fixed_threshold_no_safety_value_reaches_is_named_in_a_warning():
    with pytest.warns(UserWarning, match=r"safety_threshold=0.5 is above 0.*no action will count as safe"):
        model = safedqn(safety_threshold=0.5)
    with pytest.warns(UserWarning, match="safety_threshold=2.0 is above 0"):
        model.safety_threshold = 2.0
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        safedqn(safety_threshold=-0.1)
        safedqn(safety_threshold=0.0)


# ----------------------------------------------------------------------------- the FreeFlight envs' public surface
# (freeflight's own block: its env constructors, resets, queues, plans, the pilot and the drawing entry points)
from freeflight.pilots import HeuristicPilot  # noqa: E402
from freeflight.rendering import draw_airspace, draw_flights  # noqa: E402

flights = freeflight.multi_agent_flights


def _axes() -> Any:
    from matplotlib.figure import Figure

    return Figure().add_subplot()


def _reset_single(**kwargs: Any) -> Any:
    return FreeFlightEnv(n_routes=3).reset(**kwargs)


def _reset_parallel(**kwargs: Any) -> Any:
    return freeflight.parallel_env(n_aircraft=2).reset(**kwargs)


def _after_reset(env: Any) -> Any:
    env.reset(seed=0)
    return env


FREEFLIGHT_CASES: list[tuple[str, Callable[[], Any], type[BaseException], str]] = [
    ("ff-flights-no-scenarios", lambda: flights(0, 10), ValueError, "n_scenarios must be an int >= 1"),
    ("ff-flights-bool-scenarios", lambda: flights(True, 3), ValueError, "n_scenarios must be an int >= 1"),
    ("ff-flights-no-aircraft", lambda: flights(3, 0), ValueError, "n_aircraft must be an int >= 1"),
    ("ff-flights-too-many-aircraft", lambda: flights(3, 73), ValueError, "n_aircraft must be at most 72"),
    ("ff-flights-negative-seed", lambda: flights(2, 3, -1), ValueError, "base_seed must be an int >= 0"),
    ("ff-flights-float-seed", lambda: flights(2, 3, 1.5), ValueError, "base_seed must be an int >= 0"),
    ("ff-flights-routes", lambda: flights(2, 3, 0, 30), ValueError, "n_routes must lie within 0..25"),
    ("ff-flights-route-range", lambda: flights(2, 3, 0, (1, 2)), ValueError, "n_routes must be one int"),
    ("ff-parallel-capacity", lambda: freeflight.parallel_env(n_aircraft=100), ValueError, "n_aircraft must be at most 72"),
    ("ff-vec-capacity", lambda: freeflight.FreeFlightMultiAgentVecEnv(2, 1000), ValueError, "n_aircraft must be at most 72"),
    ("ff-route-seed-negative", lambda: FreeFlightEnv(route_seed=-1), ValueError, "route_seed must be an int >= 0"),
    ("ff-catalogue-seed", lambda: freeflight.route_catalogue("a"), ValueError, "route_seed must be an int >= 0"),
    ("ff-observation-array", lambda: FreeFlightEnv(observation=np.array("knn")), ValueError, "observation must be one of"),
    ("ff-parallel-reset-seed", lambda: _reset_parallel(seed="a"), gym.error.Error, "Seed must be a python integer"),
    ("ff-heading-nan", lambda: _reset_single(seed=0, options={"ownship_heading": float("nan")}), ValueError,
     "options['ownship_heading'] must be a finite number"),
    ("ff-heading-text", lambda: _reset_single(seed=0, options={"ownship_heading": "north"}), ValueError,
     "options['ownship_heading'] must be a finite number"),
    ("ff-speed-list", lambda: _reset_single(seed=0, options={"ownship_speed": [2.0]}), ValueError,
     "options['ownship_speed'] must be a finite number"),
    ("ff-routes-text", lambda: _reset_single(seed=0, options={"routes": "abc"}), ValueError,
     "options['routes'] must be numbers of shape"),
    ("ff-routes-outside", lambda: _reset_single(seed=0, options={"routes": [[[-100, 0], [400, 400]]]}), ValueError,
     "must run between points of the airspace"),
    ("ff-parallel-starts-text", lambda: _reset_parallel(seed=0, options={"starts": [["a", "b"], [1, 2]]}), ValueError,
     "options['starts'] must be numbers of shape (2, 2)"),
    ("ff-vec-seed-text", lambda: FreeFlightVecEnv(2).seed("a"), ValueError, "seed must be an int >= 0"),
    ("ff-vec-options-count", lambda: FreeFlightVecEnv(2).set_options([{}]), ValueError,
     "set_options takes one dict or a list of 2"),
    ("ff-vec-options-text", lambda: FreeFlightVecEnv(2).set_options("x"), TypeError, "set_options takes a dict"),
    ("ff-vec-indices-float", lambda: FreeFlightVecEnv(2).get_attr("max_steps", 1.0), TypeError,
     "env indices must be None, an int or a sequence of ints"),
    ("ff-vec-wrapper-text", lambda: FreeFlightVecEnv(2).env_is_wrapped("Monitor"), TypeError, "wrapper_class must be a class"),
    ("ff-vec-queue-text", lambda: FreeFlightVecEnv(2).queue_scenarios("ab"), TypeError, "scenarios must be an iterable"),
    ("ff-vec-queue-tags-text", lambda: FreeFlightVecEnv(2).queue_scenarios([(0, None), (1, None)], tags="ab"), TypeError,
     "tags must be an iterable"),
    ("ff-multi-queue-int", lambda: freeflight.FreeFlightMultiAgentVecEnv(1, 2).queue_scenarios(5), TypeError,
     "flights must be an iterable"),
    ("ff-parallel-agent-list", lambda: freeflight.parallel_env(n_aircraft=2).observation_space(["a"]), KeyError,
     "unknown agent"),
    ("ff-pilot-k", lambda: HeuristicPilot(k_neighbors=0), ValueError, "k_neighbors must be an int >= 1"),
    ("ff-pilot-distance", lambda: HeuristicPilot(avoid_distance=float("nan")), ValueError, "avoid_distance must be"),
    ("ff-pilot-shape", lambda: HeuristicPilot().predict(np.zeros(5)), ValueError, "observation must have shape (20,)"),
    ("ff-pilot-nan", lambda: HeuristicPilot().predict(np.full(20, np.nan)), ValueError, "observation must be finite"),
    ("ff-draw-not-env", lambda: draw_airspace(_axes(), "env"), TypeError, "env must be a FreeFlight env"),
    ("ff-draw-values", lambda: draw_airspace(_axes(), _after_reset(FreeFlightEnv()), trail_values=[1, 2]), ValueError,
     "trail_values must hold one value per trail point (1)"),
    ("ff-draw-flights-values", lambda: draw_flights(_axes(), _after_reset(freeflight.parallel_env(n_aircraft=2)), [[1.0]]),
     ValueError, "trail_values must hold one value per trail point of each aircraft"),
]  # fmt: skip


@pytest.mark.parametrize("call, error, fragment", [pytest.param(c, e, f, id=i) for i, c, e, f in FREEFLIGHT_CASES])
def test_freeflight_bad_input_raises_a_clear_error(call, error, fragment):
    test_bad_input_raises_a_clear_error(call, error, fragment)


def test_the_freeflight_case_ids_are_unique():
    ids = [case[0] for case in CASES + FREEFLIGHT_CASES]
    assert len(ids) == len(set(ids))
