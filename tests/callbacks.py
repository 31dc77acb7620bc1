"""SB3 callbacks the tests use to interrupt training, shared by the experiments' and the Ray backend's tests."""

from __future__ import annotations

from stable_baselines3.common.callbacks import BaseCallback


class Interrupt(Exception):
    """What :class:`InterruptAfter` raises: a stand-in for a killed job."""


class InterruptAfter(BaseCallback):
    """Raise :class:`Interrupt` at the first step past ``timesteps``."""

    def __init__(self, timesteps: int) -> None:
        super().__init__()
        self.timesteps = timesteps

    def _on_step(self) -> bool:
        if self.num_timesteps > self.timesteps:
            raise Interrupt("the worker was interrupted")
        return True
