"""Training progress as plain lines, for output that is not a terminal (a log file, CI, a pipe).

SB3's ``progress_bar=True`` draws a rich progress bar, which writes nothing until the end when
stdout is not a terminal, so a ``make demo > log`` looks hung. SafeDQN and RobustDQN then print
:class:`ProgressLines` instead; :func:`progress_callback` picks one for any SB3 model.
"""

from __future__ import annotations

import sys
import time

from stable_baselines3.common.callbacks import BaseCallback, ProgressBarCallback

from sb3_safedqn._checks import check_real


class ProgressLines(BaseCallback):
    """Print a line each time another ``every`` of the budget is done: transitions, elapsed and estimated time left.

    :param every: the fraction of the budget between two lines (0.1: ten lines).
    """

    def __init__(self, every: float = 0.1) -> None:
        super().__init__()
        self.every = check_real(every, "every", 0.0, 1.0, low_open=True, meaning="a fraction of the budget")
        self._started = 0.0
        self._first = 0
        self._total = 0
        self._next = 0

    def _on_training_start(self) -> None:
        self._started = time.perf_counter()
        self._first = self.num_timesteps
        # locals["total_timesteps"] is the end point SB3 trains to (num_timesteps included when resuming).
        self._total = int(self.locals["total_timesteps"]) - self._first
        self._next = self._step()

    def _step(self) -> int:
        return max(1, int(round(self.every * self._total)))

    def _on_step(self) -> bool:
        done = self.num_timesteps - self._first
        if self._total > 0 and done >= self._next:
            self._next += self._step()
            elapsed = time.perf_counter() - self._started
            left = elapsed / done * max(self._total - done, 0)
            name = type(self.model).__name__
            print(f"[{name}] {self.num_timesteps:,} transitions ({100 * min(done / self._total, 1):.0f}% of this learn): "
                  f"{elapsed:.0f} s, about {left:.0f} s left", flush=True)  # fmt: skip
        return True


def progress_callback(every: float = 0.1) -> BaseCallback:
    """SB3's progress bar on a terminal, :class:`ProgressLines` otherwise: pass it as ``learn(callback=...)``.

    :param every: see :class:`ProgressLines`.
    """
    return ProgressBarCallback() if sys.stdout.isatty() else ProgressLines(every)
