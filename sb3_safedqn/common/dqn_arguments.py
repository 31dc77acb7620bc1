"""The checks of SB3 DQN's constructor arguments, shared by SafeDQN and RobustDQN.

Both take every argument of :class:`stable_baselines3.DQN` with DQN's meaning. What DQN accepts and
gives a meaning, they accept: ``tau=0`` (a target network that never moves, as SB3's own batch-norm
test uses), ``gamma`` of 0 or 1, ``gradient_steps=-1`` (as many gradient steps as env steps
collected), an infinite ``max_grad_norm`` (no clipping), ``train_freq=(n, "episode")``. What DQN
takes without a word but cannot train with (an empty batch, a zero clipping norm, an infinite
learning rate, ``gradient_steps=0``) or crashes on deep inside (``train_freq=0``'s bare assertion,
a float size, a negative seed) is refused here with a ``ValueError`` that names the argument and
what it must be. So are values DQN silently replaces by others (a negative ``learning_starts`` or
``target_update_interval``, a ``tau`` or ``gamma`` outside [0, 1]): they are not what the user meant.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping
from typing import Any

import torch as th
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

from sb3_safedqn._checks import check_bool, check_integer, check_real, is_integer, is_real

#: The largest seed NumPy's legacy seeding (which SB3's ``set_random_seed`` uses) takes.
MAX_SEED = 2**32 - 1


def _check_train_freq(value: Any) -> None:
    if isinstance(value, TrainFreq):
        value = (value.frequency, value.unit.value)
    if is_integer(value):
        value = (value, "step")
    units = [unit.value for unit in TrainFrequencyUnit]
    if not (isinstance(value, tuple) and len(value) == 2 and is_integer(value[0]) and int(value[0]) >= 1
            and value[1] in units):  # fmt: skip
        raise ValueError(
            f"train_freq must be an int >= 1 (env steps between trainings) or a tuple (n >= 1, unit) with unit in "
            f"{units}, got {value!r}"
        )


def check_dqn_arguments(arguments: Mapping[str, Any], algorithm: str) -> None:
    """Check DQN's constructor arguments (those present in ``arguments``) as the module docstring says.

    :param arguments: argument name -> value, as the constructor received them.
    :param algorithm: the class's name, for the messages.
    :raises ValueError: naming the first argument that DQN would break on or silently replace.
    """
    checks = {
        "learning_rate": lambda v: callable(v) or check_real(v, "learning_rate", 0.0, meaning="or a schedule"),
        "buffer_size": lambda v: check_integer(v, "buffer_size", minimum=1),
        "learning_starts": lambda v: check_integer(v, "learning_starts", minimum=0),
        "batch_size": lambda v: check_integer(v, "batch_size", minimum=1),
        "tau": lambda v: check_real(v, "tau", 0.0, 1.0, meaning="the soft update coefficient; 1 for hard updates"),
        "gamma": lambda v: check_real(v, "gamma", 0.0, 1.0, meaning="the discount factor"),
        "train_freq": _check_train_freq,
        "gradient_steps": _check_gradient_steps,
        "replay_buffer_kwargs": lambda v: _check_mapping(v, "replay_buffer_kwargs"),
        "optimize_memory_usage": lambda v: check_bool(v, "optimize_memory_usage"),
        "n_steps": lambda v: check_integer(v, "n_steps", minimum=1),
        "target_update_interval": lambda v: check_integer(v, "target_update_interval", minimum=1),
        "exploration_fraction": lambda v: _check_probability(v, "exploration_fraction"),
        "exploration_initial_eps": lambda v: _check_probability(v, "exploration_initial_eps"),
        "exploration_final_eps": lambda v: _check_probability(v, "exploration_final_eps"),
        "max_grad_norm": _check_max_grad_norm,
        "stats_window_size": lambda v: check_integer(v, "stats_window_size", minimum=1),
        "tensorboard_log": _check_tensorboard_log,
        "policy_kwargs": lambda v: _check_mapping(v, "policy_kwargs"),
        "verbose": lambda v: check_integer(v, "verbose", minimum=0),
        "seed": _check_seed,
        "device": _check_device,
    }
    for name, check in checks.items():
        if name in arguments:
            try:
                check(arguments[name])
            except ValueError as error:
                raise ValueError(f"{algorithm}: {error}") from None


def _check_gradient_steps(value: Any) -> None:
    if not is_integer(value) or not (int(value) >= 1 or int(value) == -1):
        raise ValueError(
            f"gradient_steps must be an int >= 1, or -1 for as many gradient steps as env steps collected, got {value!r}"
            + (" (0 would train nothing)" if is_integer(value) and int(value) == 0 else "")
        )


def _check_probability(value: Any, name: str) -> None:
    if not (is_real(value) and 0 <= float(value) <= 1):
        raise ValueError(f"{name} is a probability and must lie in [0, 1], got {value!r}")


def _check_max_grad_norm(value: Any) -> None:
    # Infinity is DQN's way to turn clipping off; 0 would zero every gradient, NaN every parameter.
    if not (is_real(value) and not math.isnan(float(value)) and float(value) > 0):
        raise ValueError(f"max_grad_norm must be a number > 0 (the gradient clipping norm; inf: no clipping), got {value!r}")


def _check_mapping(value: Any, name: str) -> None:
    if value is not None and not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a dict or None, got {value!r}")


def _check_tensorboard_log(value: Any) -> None:
    if value is not None and not isinstance(value, (str, os.PathLike)):
        raise ValueError(f"tensorboard_log must be a folder path (str) or None, got {value!r}")


def _check_seed(value: Any) -> None:
    if value is not None and not (is_integer(value) and 0 <= int(value) <= MAX_SEED):
        raise ValueError(f"seed must be None or an int in [0, 2**32 - 1], got {value!r}")


def _check_device(value: Any) -> None:
    if isinstance(value, th.device) or value == "auto":
        return
    try:
        th.device(value)
    except (RuntimeError, TypeError):
        expected = "'auto', a torch device or its name ('cpu', 'cuda', 'cuda:0', ...)"
        raise ValueError(f"device must be {expected}, got {value!r}") from None


def check_learn_budget(model: OffPolicyAlgorithm, total_timesteps: Any, reset_num_timesteps: bool) -> None:
    """Check ``learn``'s budget: an int, at least 1 for a fresh count; warn when it ends before any gradient step.

    A resumed run (``reset_num_timesteps=False``) may pass 0 or less: SB3 then trains until ``num_timesteps``
    reaches ``num_timesteps + total_timesteps``, and a run already there passes what is left.

    :param model: the model about to learn.
    :param total_timesteps: ``learn``'s argument.
    :param reset_num_timesteps: ``learn``'s argument.
    :raises ValueError: for a non-integer budget, or one below 1 with a fresh count (it would train nothing).
    """
    check_integer(total_timesteps, "total_timesteps")
    if reset_num_timesteps and total_timesteps < 1:
        raise ValueError(f"total_timesteps must be >= 1 (transitions to collect), got {total_timesteps!r}")
    start = 0 if reset_num_timesteps else model.num_timesteps
    train_freq = model.train_freq
    if not isinstance(train_freq, TrainFreq) or train_freq.unit != TrainFrequencyUnit.STEP or total_timesteps < 1:
        return  # episodes end when they end: the last rollout's length is not known in advance
    # SB3 collects whole rollouts of train_freq env steps (n_envs transitions each) until the budget is
    # reached, and trains after a rollout that ends past learning_starts.
    rollout = train_freq.frequency * model.n_envs
    end = start + math.ceil(total_timesteps / rollout) * rollout
    if end <= model.learning_starts:
        warnings.warn(
            f"learn({total_timesteps}) ends at {end:,} transitions, not past learning_starts={model.learning_starts:,}: "
            "no gradient step will be taken (collect more transitions, or lower learning_starts)",
            stacklevel=4,
        )
