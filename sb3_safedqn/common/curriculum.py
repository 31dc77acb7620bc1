"""A curriculum over training environments: the model trains on one VecEnv, then on the next, at set transitions.

SB3's replay buffers hold ``n_envs`` rows, so every stage's VecEnv must have as many rows and the same
spaces; what changes is what the rows play. For a curriculum over traffic density in multi-agent
FreeFlight, keep the rows and trade airspaces for aircraft: 64 airspaces of 5 aircraft, then 32 of
10, then 16 of 20 (320 rows each), with ``Airspaces`` the env package's ``FreeFlightMultiAgentVecEnv``
(docs/multi_agent.md; this library imports no env)::

    stages = [(0, lambda: Airspaces(64, 5)), (200_000, lambda: Airspaces(32, 10)), (400_000, lambda: Airspaces(16, 20))]
    curriculum = EnvCurriculum(stages)
    model = SafeDQN("MlpPolicy", curriculum.env_at(0)).learn(1_000_000, callback=curriculum)

The switch happens at the end of a rollout (never inside one), so every stored transition is one of
a single env; the episodes running in the old env end there without a ``done``, as when a run is
interrupted. A resumed run (``learn(..., reset_num_timesteps=False)``) switches at once to the stage
its transition count is in, unless it was loaded with :meth:`EnvCurriculum.env_at` of that count. A
switched-to env is seeded from the model's seed and the transition count (``continuation_seed``, when the model has a seed),
so a run with a curriculum is as reproducible as one without.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize

from sb3_safedqn._checks import is_integer
from sb3_safedqn.common.resume import continuation_seed


class EnvCurriculum(BaseCallback):
    """Switch the model's training env at the transitions of ``stages``.

    :param stages: ``(first transition, make_env)`` pairs, in increasing order, the first at 0;
        ``make_env()`` returns the stage's VecEnv (as many rows as the model's, the same spaces).
    :param verbose: 1 prints a line at every switch.
    """

    def __init__(self, stages: Sequence[tuple[int, Callable[[], VecEnv]]], verbose: int = 0) -> None:
        super().__init__(verbose)
        stages = list(stages)
        starts = [stage[0] if isinstance(stage, tuple) and len(stage) == 2 else None for stage in stages]
        if not stages or any(not is_integer(s) for s in starts) or starts[0] != 0 or starts != sorted(set(starts)):
            raise ValueError(
                f"stages must be (first transition, make_env) pairs with distinct int starts in increasing order, "
                f"the first at 0; got starts {starts}"
            )
        if not all(callable(make) for _, make in stages):
            raise ValueError("each stage's make_env must be a callable that returns a VecEnv")
        self.stages = stages
        #: The stage the model trains in (its index in ``stages``).
        self.stage = 0
        self._built: tuple[int, VecEnv] | None = None

    def stage_at(self, timesteps: int) -> int:
        """The index of the stage that ``timesteps`` transitions are in."""
        return max(i for i, (start, _) in enumerate(self.stages) if start <= timesteps)

    def env_at(self, timesteps: int) -> VecEnv:
        """A new VecEnv of the stage that ``timesteps`` transitions are in (the env to build or load a model with)."""
        stage = self.stage_at(timesteps)
        env = self.stages[stage][1]()
        if not isinstance(env, VecEnv):
            raise TypeError(f"a stage's make_env must return an SB3 VecEnv, got {type(env).__name__}")
        self._built = (stage, env)
        return env

    def _on_training_start(self) -> None:
        # A fresh run starts in the env it was given; a resumed one may be past later stages already,
        # unless it was given this stage's env (env_at of its transition count).
        self.stage = self.stage_at(self.model.num_timesteps)
        given = self._built is not None and self._built == (self.stage, self.model.env)
        if self.model.num_timesteps > 0 and self.stage > 0 and not given:
            self._switch(self.stage)

    def _on_rollout_end(self) -> None:
        stage = self.stage_at(self.model.num_timesteps)
        if stage != self.stage:
            self._switch(stage)

    def _on_step(self) -> bool:
        return True

    def _switch(self, stage: int) -> None:
        model = self.model
        env = self.env_at(self.stages[stage][0])
        old = model.env
        if env.num_envs != model.n_envs:
            raise ValueError(
                f"stage {stage}'s env has {env.num_envs} rows, the model's replay buffer {model.n_envs}: every stage "
                "needs as many rows (for multi-agent FreeFlight, trade airspaces for aircraft)"
            )
        model.set_env(env, force_reset=False)  # checks the spaces
        if model.seed is not None:
            env.seed(continuation_seed(model.seed, model.num_timesteps))
        model._last_obs = env.reset()  # type: ignore[assignment]
        model._last_episode_starts = np.ones((env.num_envs,), dtype=bool)
        normalizer = unwrap_vec_normalize(env)
        if normalizer is not None:
            model._last_original_obs = normalizer.get_original_obs()
        if old is not None and old is not env:
            old.close()
        self.stage = stage
        if self.verbose:
            print(f"EnvCurriculum: stage {stage} from {model.num_timesteps:,} transitions", flush=True)
