"""SafetyEvalCallback: SB3's EvalCallback with the safety metrics."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_safedqn._checks import check_integer
from sb3_safedqn.evaluation.protocols import Scenario
from sb3_safedqn.evaluation.records import DEFAULT_KEYS, HIGHER_IS_BETTER, MAX_EPISODE_STEPS, METRIC_NAMES, OutcomeKeys
from sb3_safedqn.evaluation.runners import evaluate_safety, make_plan


class SafetyEvalCallback(BaseCallback):
    """Like SB3's ``EvalCallback``, with the safety metrics: every ``eval_freq`` training steps it runs
    :func:`~sb3_safedqn.evaluation.evaluate_safety`, logs ``safety/<metric>`` (the reported ones) to
    the model's logger (TensorBoard included) and can keep the best model by a chosen metric.

    :param eval_env: the evaluation env (Gymnasium env or VecEnv).
    :param scenarios: ``(seed, options)`` pairs, or use ``seeds`` with ``options``, or ``n_episodes``.
    :param seeds: reset seeds.
    :param options: reset options used with ``seeds``.
    :param n_episodes: unseeded episodes, when no scenarios are given.
    :param eval_freq: evaluate every this many calls of the callback (env steps of the vec env).
    :param best_metric: metric that decides the best model (for instance ``"collision_rate"``); None keeps none.
    :param higher_is_better: direction of ``best_metric``; by default True for success rate and score,
        False for the other metrics.
    :param best_model_save_path: folder for ``best_model.zip``.
    :param deterministic: passed to ``predict``.
    :param verbose: 1 prints a line per evaluation.
    :param collision_key: as in :func:`~sb3_safedqn.evaluation.evaluate_safety`.
    :param success_key: as in ``evaluate_safety``.
    :param conflict_key: as in ``evaluate_safety``.
    :param safety_key: as in ``evaluate_safety``.
    :param max_episode_steps: as in ``evaluate_safety``.
    :param n_bootstrap: as in ``evaluate_safety``; the callback logs no intervals, so 0 saves the time.
    """

    HIGHER_IS_BETTER = HIGHER_IS_BETTER

    def __init__(
        self,
        eval_env: gym.Env | VecEnv,
        scenarios: Sequence[Scenario] | None = None,
        seeds: Sequence[int] | None = None,
        options: dict[str, Any] | None = None,
        n_episodes: int | None = None,
        eval_freq: int = 10_000,
        best_metric: str | None = None,
        higher_is_better: bool | None = None,
        best_model_save_path: str | None = None,
        deterministic: bool = True,
        verbose: int = 1,
        *,
        collision_key: str | None = DEFAULT_KEYS.collision,
        success_key: str | None = DEFAULT_KEYS.success,
        conflict_key: str | None = DEFAULT_KEYS.conflict,
        safety_key: str | None = DEFAULT_KEYS.safety,
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        n_bootstrap: int = 2000,
    ) -> None:
        super().__init__(verbose)
        make_plan(n_episodes, seeds, options, scenarios)  # validate now, not at the first evaluation
        keys = OutcomeKeys(collision_key, success_key, conflict_key, safety_key)
        if best_metric is not None and best_metric not in METRIC_NAMES:
            raise ValueError(f"best_metric must be one of {METRIC_NAMES}, got {best_metric!r}")
        unreported = {"collision_rate": keys.collision is None, "success_rate": keys.success is None,
                      "mean_steps": keys.success is None, "conflict_rate": not keys.reports_conflicts}  # fmt: skip
        if best_metric is not None and unreported.get(best_metric, False):
            raise ValueError(f"best_metric {best_metric!r} is not reported with these outcome keys ({keys})")
        self.eval_freq = check_integer(eval_freq, "eval_freq", minimum=1)
        if max_episode_steps is not None:
            check_integer(max_episode_steps, "max_episode_steps", minimum=1)
        self.n_bootstrap = check_integer(n_bootstrap, "n_bootstrap", minimum=0)
        self.eval_env, self.scenarios, self.seeds, self.options, self.n_episodes = (
            eval_env,
            scenarios,
            seeds,
            options,
            n_episodes,
        )
        self.keys, self.max_episode_steps = keys, max_episode_steps
        self.best_metric, self.best_model_save_path = best_metric, best_model_save_path
        self.higher_is_better = best_metric in self.HIGHER_IS_BETTER if higher_is_better is None else higher_is_better
        self.deterministic = deterministic
        self.best_value: float | None = None
        self.history: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq:
            return True
        keys = self.keys
        metrics = evaluate_safety(
            self.model, self.eval_env, n_episodes=self.n_episodes, seeds=self.seeds, options=self.options,
            scenarios=self.scenarios, deterministic=self.deterministic, n_bootstrap=self.n_bootstrap,
            collision_key=keys.collision, success_key=keys.success, conflict_key=keys.conflict, safety_key=keys.safety,
            max_episode_steps=self.max_episode_steps,
        )  # fmt: skip
        summary = metrics.as_dict()
        self.history.append({"timesteps": self.num_timesteps, **summary})
        for name in METRIC_NAMES:
            if summary[name] is not None:
                self.logger.record(f"safety/{name}", summary[name])
        if metrics.attack_frequency is not None:
            self.logger.record("safety/attack_frequency", metrics.attack_frequency)
        self.logger.dump(self.num_timesteps)
        if self.verbose:
            reported = ", ".join(
                f"{name.removesuffix('_rate').replace('_', '-')} {summary[name]:.4f}" for name in
                ("success_rate", "collision_rate", "conflict_rate", "max_step_rate") if summary[name] is not None
            )  # fmt: skip
            print(f"step {self.num_timesteps}: {reported}, score {metrics.mean_score:.3f}")
        if self.best_metric is not None:
            value = float(summary[self.best_metric])
            better = self.best_value is None or (value > self.best_value if self.higher_is_better else value < self.best_value)
            if better and not math.isnan(value):
                self.best_value = value
                if self.best_model_save_path is not None:
                    os.makedirs(self.best_model_save_path, exist_ok=True)
                    self.model.save(os.path.join(self.best_model_save_path, "best_model"))
        return True
