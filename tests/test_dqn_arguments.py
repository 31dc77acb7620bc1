"""SafeDQN and RobustDQN take SB3 DQN's constructor arguments as DQN does: every value DQN gives a meaning is
accepted and trains, and every value DQN breaks on (or silently replaces) is refused with a clear error.

Each case runs DQN, SafeDQN and RobustDQN on the same value."""

from __future__ import annotations

import warnings

import pytest
import torch as th
from stable_baselines3 import DQN

from sb3_safedqn import RobustDQN, SafeDQN
from tests.envs import SplitRewardEnv

SMALL = {"learning_starts": 10, "buffer_size": 200, "batch_size": 8, "seed": 0, "target_update_interval": 20}
INF, NAN = float("inf"), float("nan")

#: Values DQN gives a meaning: all three construct and train.
ACCEPTED = [
    ("learning_rate", 0.0), ("learning_rate", lambda progress: 1e-3 * progress), ("buffer_size", 1),
    ("learning_starts", 0), ("batch_size", 1), ("tau", 0.0), ("tau", 0.5), ("gamma", 0.0), ("gamma", 1.0),
    ("train_freq", 1), ("train_freq", (2, "episode")), ("train_freq", (3, "step")), ("gradient_steps", -1), ("n_steps", 3),
    ("gradient_steps", 2), ("target_update_interval", 1), ("exploration_fraction", 0.0),
    ("exploration_initial_eps", 0.0), ("exploration_final_eps", 1.0), ("max_grad_norm", INF), ("max_grad_norm", 0.5),
    ("stats_window_size", 1), ("verbose", 2), ("seed", None), ("seed", 2**32 - 1), ("device", "cpu"),
    ("device", th.device("cpu")), ("policy_kwargs", {"net_arch": [8]}), ("replay_buffer_kwargs", {}),
]  # fmt: skip

#: Values DQN raises on deep inside (a bare assertion, a TypeError from NumPy, torch's device parser), trains
#: nothing or NaN with, or replaces silently by another value. ``dqn`` says which, and the test checks it.
REFUSED = [
    ("learning_rate", -1e-3, "raises"), ("learning_rate", NAN, "raises"), ("learning_rate", INF, "nan"),
    ("buffer_size", 0, "replaces"), ("buffer_size", 1.5, "raises"), ("learning_starts", -5, "replaces"),
    ("learning_starts", 2.5, "replaces"), ("batch_size", 0, "replaces"), ("tau", -0.1, "replaces"), ("tau", 1.5, "replaces"),
    ("gamma", 1.5, "replaces"), ("train_freq", 0, "raises"), ("train_freq", (0, "step"), "raises"),
    ("train_freq", (2, "bad"), "raises"), ("train_freq", 2.5, "raises"), ("gradient_steps", 0, "trains nothing"),
    ("gradient_steps", -3, "replaces"), ("gradient_steps", 1.5, "raises"), ("replay_buffer_kwargs", "x", "raises"),
    ("optimize_memory_usage", "yes", "raises"), ("n_steps", 0, "replaces"), ("n_steps", 1.5, "raises"),
    ("target_update_interval", 0, "replaces"), ("exploration_fraction", 1.5, "replaces"),
    ("exploration_final_eps", 1.2, "replaces"), ("max_grad_norm", 0.0, "trains nothing"), ("max_grad_norm", NAN, "nan"),
    ("max_grad_norm", -1.0, "replaces"), ("stats_window_size", 0, "replaces"), ("stats_window_size", -1, "raises"),
    ("tensorboard_log", 5, "raises"), ("policy_kwargs", "x", "raises"), ("verbose", "1", "raises"),
    ("verbose", -1, "replaces"), ("seed", -1, "raises"), ("seed", 2**40, "raises"), ("seed", 1.5, "raises"),
    ("device", "nonsense", "raises"),
]  # fmt: skip


def _train(cls: type, name: str, value: object) -> object:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = cls("MlpPolicy", SplitRewardEnv(), **{**SMALL, name: value})
        return model.learn(80)


def _parameters(model: object) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])  # type: ignore[attr-defined]


@pytest.mark.parametrize(("name", "value"), ACCEPTED, ids=[f"{n}={v!r}"[:40] for n, v in ACCEPTED])
def test_what_dqn_accepts_safedqn_and_robustdqn_accept(name, value):
    for cls in (DQN, SafeDQN, RobustDQN):
        model = _train(cls, name, value)
        assert model.num_timesteps >= 80, cls.__name__
        assert bool(th.isfinite(_parameters(model)).all()), cls.__name__


@pytest.mark.parametrize(("name", "value", "dqn"), REFUSED, ids=[f"{n}={v!r}"[:40] for n, v, _ in REFUSED])
def test_what_dqn_breaks_on_safedqn_and_robustdqn_refuse_by_name(name, value, dqn):
    for cls in (SafeDQN, RobustDQN):
        with pytest.raises(ValueError, match=f"{cls.__name__}: {name}"):
            cls("MlpPolicy", SplitRewardEnv(), **{**SMALL, name: value})
    # What DQN itself does with the value, so that each refusal stays justified.
    try:
        model = _train(DQN, name, value)
    except Exception:
        assert dqn == "raises", f"DQN raised on {name}={value!r}"
        return
    assert dqn != "raises", f"DQN took {name}={value!r}"
    if dqn == "nan":
        assert not bool(th.isfinite(_parameters(model)).all())
    elif dqn == "trains nothing":
        fresh = DQN("MlpPolicy", SplitRewardEnv(), **{**SMALL, name: value})
        assert th.equal(_parameters(model), _parameters(fresh))


def test_tau_zero_keeps_the_target_network_fixed_as_in_dqn():
    model = SafeDQN("MlpPolicy", SplitRewardEnv(), **{**SMALL, "tau": 0.0})
    before = [p.detach().clone() for p in model.q_net_target.parameters()]
    model.learn(200)
    assert all(th.equal(a, b) for a, b in zip(before, model.q_net_target.parameters(), strict=True))
    assert not all(th.equal(a, b) for a, b in zip(before, model.q_net.parameters(), strict=True))


@pytest.mark.parametrize("cls", [SafeDQN, RobustDQN])
def test_learn_refuses_an_empty_budget_and_warns_when_no_gradient_step_comes(cls):
    model = cls("MlpPolicy", SplitRewardEnv(), **SMALL)
    for budget in (-5, 0):
        with pytest.raises(ValueError, match="total_timesteps must be >= 1"):
            model.learn(budget)
    with pytest.raises(ValueError, match="total_timesteps must be an int"):
        model.learn(10.5)
    with pytest.warns(UserWarning, match="no gradient step"):
        model.learn(SMALL["learning_starts"] - 4)  # rollouts of 4 steps: 8 transitions
    assert model._n_updates == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # past learning_starts: no warning
        model.learn(40, reset_num_timesteps=False)
    assert model._n_updates > 0
    model.learn(0, reset_num_timesteps=False)  # a resumed run with nothing left is no error


def test_the_cases_cover_every_dqn_constructor_argument():
    import inspect

    covered = {name for name, _ in ACCEPTED} | {name for name, _, _ in REFUSED}
    # The env and the policy are checked elsewhere; replay_buffer_class (SafeDQN needs a safety buffer) and
    # optimize_memory_usage=True (a SB3 error of its own) have their tests in test_buffers / test_safedqn.
    own_tests = {"self", "policy", "env", "replay_buffer_class", "_init_setup_model"}
    assert set(inspect.signature(DQN.__init__).parameters) - own_tests <= covered
