"""Learning-rate schedules as JSON data, so that a job spec can carry them.

``learning_rate`` in a spec's hyperparameters is one of:

* a number: constant;
* ``"lin_<initial>"``: rl-zoo3's linear schedule, from ``initial`` to 0 over training;
* ``{"schedule": "exponential", "initial": 1e-4, "decay": 0.9999, "every": 80}``: multiplied by
  ``decay`` every ``every`` training transitions (all envs together), as a learning-rate scheduler
  stepped on that cadence. The paper's "learning rate 0.0001, learning rate decay 0.9999" does not
  say what the decay is counted in; ``every`` makes the choice explicit.
"""

from __future__ import annotations

import math
from typing import Any

from stable_baselines3.common.utils import LinearSchedule


class ExponentialSchedule:
    """``initial * decay ** (t // every)`` at training transition ``t`` of a run of ``total_timesteps``.

    SB3 calls a schedule with the remaining progress ``p = 1 - t / total_timesteps``.

    :param initial: the learning rate at the start.
    :param decay: the factor applied every ``every`` transitions, in (0, 1].
    :param every: transitions between two decays.
    :param total_timesteps: the run's training transitions.
    """

    def __init__(self, initial: float, decay: float, every: int, total_timesteps: int) -> None:
        if not (isinstance(initial, (int, float)) and math.isfinite(initial) and initial > 0):
            raise ValueError(f"initial must be a finite learning rate > 0, got {initial!r}")
        if not (isinstance(decay, (int, float)) and 0 < decay <= 1):
            raise ValueError(f"decay must lie in (0, 1], got {decay!r}")
        for name, value in (("every", every), ("total_timesteps", total_timesteps)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        self.initial, self.decay, self.every, self.total_timesteps = float(initial), float(decay), every, total_timesteps

    def __call__(self, progress_remaining: float) -> float:
        timesteps = round((1.0 - progress_remaining) * self.total_timesteps)
        return self.initial * self.decay ** (timesteps // self.every)

    def __repr__(self) -> str:
        return f"ExponentialSchedule(initial={self.initial}, decay={self.decay}, every={self.every})"


def validate_learning_rate(value: Any) -> None:
    """Check a spec's ``learning_rate`` now, so that a bad one fails when the spec is made, not hours later."""
    build_learning_rate(value, total_timesteps=1)


def build_learning_rate(value: Any, total_timesteps: int) -> Any:
    """The value SB3 takes for ``learning_rate``: a float or a schedule (see the module docstring)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"learning_rate must be a finite number > 0, got {value!r}")
        return float(value)
    if isinstance(value, str) and value.startswith("lin_"):
        try:
            initial = float(value[len("lin_") :])
        except ValueError:
            raise ValueError(f"learning_rate {value!r}: expected 'lin_<number>' as rl-zoo3 writes it") from None
        return LinearSchedule(initial, 0.0, 1.0)
    if isinstance(value, dict) and value.get("schedule") == "exponential":
        unknown = sorted(set(value) - {"schedule", "initial", "decay", "every"})
        missing = sorted({"initial", "decay", "every"} - set(value))
        if unknown or missing:
            raise ValueError(f"exponential learning_rate needs initial, decay and every; missing {missing}, unknown {unknown}")
        return ExponentialSchedule(value["initial"], value["decay"], value["every"], total_timesteps)
    raise ValueError(
        f"learning_rate must be a number, 'lin_<initial>' or "
        f"{{'schedule': 'exponential', 'initial': ..., 'decay': ..., 'every': ...}}, got {value!r}"
    )
