"""Safety evaluation: the paper's Table 1 metrics, with bootstrap confidence intervals, on paired scenarios.

Metric definitions (DESIGN.md, "Metrics"):

* collision rate: episodes that ended in a collision / episodes;
* conflict rate: env steps in conflict / env steps, over all episodes (``info["conflict_steps"]`` and
  ``info["env_steps"]`` when the env reports them, otherwise decisions with ``is_conflict`` / decisions);
* max-step rate: episodes truncated at the step limit / episodes;
* mean steps: env steps to the goal, over successful episodes;
* mean score: mean total reward per episode;
* success rate: episodes that reached the goal / episodes;
* attack frequency: attacked decisions / decisions, from the ``info["attack"]`` records a
  :class:`~sb3_safedqn.attacks.VecAttack` adds.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

REQUIRED_INFO_KEYS = ("is_collision", "is_conflict", "is_success")
RATE_NAMES = ("success_rate", "collision_rate", "conflict_rate", "max_step_rate")


class Predictor(Protocol):
    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False) -> Any: ...


Scenario = tuple[int, dict[str, Any] | None]


@dataclass
class EpisodeRecords:
    """Per-episode outcomes, in scenario order."""

    seeds: list[int | None] = field(default_factory=list)
    collision: list[bool] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)
    env_steps: list[int] = field(default_factory=list)
    conflict_steps: list[int] = field(default_factory=list)
    score: list[float] = field(default_factory=list)
    decisions: list[int] = field(default_factory=list)
    attacked: list[int] = field(default_factory=list)
    attack_reported: list[bool] = field(default_factory=list)

    def append(self, seed: int | None, episode: _Episode) -> None:
        self.seeds.append(seed)
        self.collision.append(episode.collision)
        self.success.append(episode.success)
        self.truncated.append(episode.truncated)
        self.env_steps.append(episode.env_steps)
        self.conflict_steps.append(episode.conflict_steps)
        self.score.append(episode.score)
        self.decisions.append(episode.decisions)
        self.attacked.append(episode.attacked)
        self.attack_reported.append(episode.attack_reported)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: np.asarray(values) for name, values in asdict(self).items() if name != "seeds"}


@dataclass
class SafetyMetrics:
    """The Table 1 metrics of one evaluation. Rates are fractions in [0, 1]; ``ci`` holds 95% bootstrap intervals."""

    episodes: int
    success_rate: float
    collision_rate: float
    conflict_rate: float
    max_step_rate: float
    mean_steps: float  # env steps to the goal over successful episodes (nan when none succeeded)
    mean_score: float
    attack_frequency: float | None
    ci: dict[str, tuple[float, float]]
    records: EpisodeRecords

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (without the per-episode records)."""
        out = {name: getattr(self, name) for name in ("episodes", *RATE_NAMES, "mean_steps", "mean_score", "attack_frequency")}
        out["ci"] = {name: list(interval) for name, interval in self.ci.items()}
        return out

    def __str__(self) -> str:
        def pct(name: str) -> str:
            low, high = self.ci[name]
            return f"{100 * getattr(self, name):.2f}% [{100 * low:.2f}, {100 * high:.2f}]"

        lines = [
            f"episodes        {self.episodes}",
            f"success rate    {pct('success_rate')}",
            f"collision rate  {pct('collision_rate')}",
            f"conflict rate   {pct('conflict_rate')}",
            f"max-step rate   {pct('max_step_rate')}",
            f"mean steps      {self.mean_steps:.1f} (env steps to the goal)",
            f"mean score      {self.mean_score:.3f}",
        ]
        if self.attack_frequency is not None:
            lines.append(f"attack freq.    {100 * self.attack_frequency:.2f}%")
        return "\n".join(lines)


@dataclass
class _Episode:
    collision: bool = False
    success: bool = False
    truncated: bool = False
    env_steps: int = 0
    conflict_steps: int = 0
    score: float = 0.0
    decisions: int = 0
    attacked: int = 0
    attack_reported: bool = False

    def add_step(self, reward: float, info: dict[str, Any]) -> None:
        missing = [key for key in REQUIRED_INFO_KEYS if key not in info]
        if missing:
            raise KeyError(
                f"evaluate_safety needs {list(REQUIRED_INFO_KEYS)} in every step's info; missing {missing}, "
                f"keys present: {sorted(info)}"
            )
        self.decisions += 1
        self.score += float(reward)
        steps = int(info.get("env_steps", 1))
        self.env_steps += steps
        self.conflict_steps += (
            int(info["conflict_steps"]) if "conflict_steps" in info else int(bool(info["is_conflict"])) * steps
        )
        attack = info.get("attack")
        if isinstance(attack, dict):
            self.attack_reported = True
            self.attacked += int(bool(attack.get("attacked")))

    def finish(self, info: dict[str, Any], truncated: bool) -> None:
        self.collision = bool(info["is_collision"])
        self.success = bool(info["is_success"])
        self.truncated = bool(truncated) and not (self.collision or self.success)


def evaluate_safety(
    model: Predictor,
    env: gym.Env | VecEnv,
    n_episodes: int | None = None,
    seeds: Sequence[int] | None = None,
    deterministic: bool = True,
    options: dict[str, Any] | None = None,
    scenarios: Sequence[Scenario] | None = None,
    n_bootstrap: int = 2000,
    ci_seed: int = 0,
) -> SafetyMetrics:
    """Run episodes and measure the safety metrics.

    Paired scenarios: pass ``seeds`` (with optional ``options`` for every reset), or ``scenarios``
    as ``(seed, options)`` pairs; every model evaluated with the same list meets the same cases.
    Without them, ``n_episodes`` unseeded episodes are run.

    :param model: anything with SB3's ``predict`` (an SB3 model, a SafeDQN, a hand-written pilot).
    :param env: a Gymnasium env or an SB3 VecEnv (a :class:`~sb3_safedqn.attacks.VecAttack` included).
        With a VecEnv every sub-env plays one scenario at a time and the batch is predicted at once.
    :param n_episodes: number of episodes when no scenarios are given.
    :param seeds: reset seeds, one per episode.
    :param deterministic: passed to ``predict``.
    :param options: reset options used with ``seeds`` (for instance ``{"n_routes": 10}``).
    :param scenarios: ``(seed, options)`` pairs, instead of ``seeds`` and ``options``.
    :param n_bootstrap: bootstrap resamples for the confidence intervals.
    :param ci_seed: seed of the bootstrap.
    """
    plan = _plan(n_episodes, seeds, options, scenarios)
    if isinstance(env, VecEnv) and callable(getattr(env.unwrapped, "queue_scenarios", None)):
        records = _run_queued(model, env, plan, deterministic)
    elif isinstance(env, VecEnv):
        records = _run_vec(model, env, plan, deterministic)
    else:
        records = _run_single(model, env, plan, deterministic)
    return summarize(records, n_bootstrap=n_bootstrap, ci_seed=ci_seed)


def _plan(
    n_episodes: int | None,
    seeds: Sequence[int] | None,
    options: dict[str, Any] | None,
    scenarios: Sequence[Scenario] | None,
) -> list[tuple[int | None, dict[str, Any] | None]]:
    given = sum(x is not None for x in (n_episodes, seeds, scenarios))
    if given != 1:
        raise ValueError("pass exactly one of n_episodes, seeds or scenarios")
    if scenarios is not None:
        if options is not None:
            raise ValueError("options go inside scenarios as (seed, options) pairs")
        plan = [(int(seed), opts) for seed, opts in scenarios]
    elif seeds is not None:
        plan = [(int(seed), options) for seed in seeds]
    else:
        if not isinstance(n_episodes, int) or isinstance(n_episodes, bool) or n_episodes < 1:
            raise ValueError(f"n_episodes must be an int >= 1, got {n_episodes!r}")
        plan = [(None, options)] * n_episodes
    if not plan:
        raise ValueError("no episodes to evaluate: the seeds or scenarios are empty")
    return plan


def _run_single(model: Predictor, env: gym.Env, plan: list, deterministic: bool) -> EpisodeRecords:
    records = EpisodeRecords()
    for seed, options in plan:
        obs, _ = env.reset(seed=seed, options=options)
        episode = _Episode()
        while True:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, info = env.step(action)
            episode.add_step(float(reward), info)
            if terminated or truncated:
                episode.finish(info, truncated)
                break
        records.append(seed, episode)
    return records


def _run_vec(model: Predictor, venv: VecEnv, plan: list, deterministic: bool) -> EpisodeRecords:
    """Each sub-env plays one scenario of the plan at a time; the finished ones wait for the round to end.

    SB3 VecEnvs reset a sub-env by themselves when an episode ends, without a seed, so paired
    scenarios are dealt out in rounds of ``num_envs``: seed every sub-env, reset, play until every
    one has finished its scenario, discard what the finished ones did meanwhile.
    """
    n = venv.num_envs
    results: list[tuple[int | None, _Episode] | None] = [None] * len(plan)
    for start in range(0, len(plan), n):
        chunk = plan[start : start + n]
        seeds = [seed for seed, _ in chunk] + [None] * (n - len(chunk))
        _seed_each(venv, seeds)
        venv.set_options([opts or {} for _, opts in chunk] + [{}] * (n - len(chunk)))
        obs = venv.reset()
        episodes = [_Episode() for _ in range(n)]
        active = np.array([i < len(chunk) for i in range(n)])
        while active.any():
            actions = _predict_batch(model, venv, obs, deterministic)
            obs, rewards, dones, infos = venv.step(actions)
            for i in np.flatnonzero(active):
                episodes[i].add_step(float(rewards[i]), infos[i])
                if dones[i]:
                    episodes[i].finish(infos[i], bool(infos[i].get("TimeLimit.truncated", False)))
                    results[start + i] = (chunk[i][0], episodes[i])
                    active[i] = False
    records = EpisodeRecords()
    for item in results:
        assert item is not None
        records.append(*item)
    return records


def _run_queued(model: Predictor, venv: VecEnv, plan: list, deterministic: bool) -> EpisodeRecords:
    """A VecEnv whose base takes a scenario queue (FreeFlightVecEnv): every sub-env starts the next
    scenario as soon as it finishes one, so the batch stays full until the queue runs dry."""
    base: Any = venv.unwrapped
    base.clear_queue()
    base.queue_scenarios(plan, tags=range(len(plan)))
    obs = venv.reset()
    n = venv.num_envs
    results: list[tuple[int | None, _Episode] | None] = [None] * len(plan)
    episodes = [_Episode() for _ in range(n)]
    tags = list(base.episode_tags)
    remaining = len(plan)
    while remaining:
        actions = _predict_batch(model, venv, obs, deterministic)
        obs, rewards, dones, infos = venv.step(actions)
        for i in range(n):
            if tags[i] is None:
                continue
            episodes[i].add_step(float(rewards[i]), infos[i])
            if dones[i]:
                episodes[i].finish(infos[i], bool(infos[i].get("TimeLimit.truncated", False)))
                results[tags[i]] = (plan[tags[i]][0], episodes[i])
                remaining -= 1
                episodes[i] = _Episode()
        tags = list(base.episode_tags)
    base.clear_queue()
    records = EpisodeRecords()
    for item in results:
        assert item is not None
        records.append(*item)
    return records


def _predict_batch(model: Predictor, venv: VecEnv, obs: Any, deterministic: bool) -> np.ndarray:
    # Under an attack on this very model, the attack already knows the clean decisions of the rows it left alone.
    if getattr(venv, "model", None) is model and callable(getattr(venv, "model_actions", None)):
        return venv.model_actions(obs, deterministic=deterministic)  # type: ignore[attr-defined]
    return model.predict(obs, deterministic=deterministic)[0]


def _seed_each(venv: VecEnv, seeds: list[int | None]) -> None:
    """Give every sub-env its own seed for its next reset."""
    given = [seed for seed in seeds if seed is not None]
    if not given:
        return
    if all(seed == seeds[0] + i for i, seed in enumerate(given)):
        venv.seed(seeds[0])  # the public API: seed + index for each sub-env
    else:
        # VecEnv.seed only takes one base seed; arbitrary per-env seeds go where VecEnv.reset reads them.
        venv.unwrapped._seeds = list(seeds)  # type: ignore[attr-defined]


def summarize(records: EpisodeRecords, n_bootstrap: int = 2000, ci_seed: int = 0) -> SafetyMetrics:
    """Metrics and bootstrap intervals from per-episode records (resampling episodes with replacement).

    The attack frequency is reported when the episodes' infos carried ``info["attack"]`` records.
    """
    arrays = records.arrays()
    n = len(arrays["score"])
    if n == 0:
        raise ValueError("no episodes were recorded")
    rng = np.random.default_rng(ci_seed)
    resamples = rng.integers(0, n, size=(n_bootstrap, n))

    def interval(values: np.ndarray) -> tuple[float, float]:
        low, high = np.percentile(values, [2.5, 97.5])
        return float(low), float(high)

    env_steps = arrays["env_steps"].astype(float)
    conflict = arrays["conflict_steps"].astype(float)
    per_episode_rates = {
        "success_rate": arrays["success"].astype(float),
        "collision_rate": arrays["collision"].astype(float),
        "max_step_rate": arrays["truncated"].astype(float),
    }
    metrics: dict[str, float] = {name: float(values.mean()) for name, values in per_episode_rates.items()}
    ci = {name: interval(values[resamples].mean(axis=1)) for name, values in per_episode_rates.items()}
    metrics["conflict_rate"] = float(conflict.sum() / max(env_steps.sum(), 1.0))
    ci["conflict_rate"] = interval(conflict[resamples].sum(axis=1) / np.maximum(env_steps[resamples].sum(axis=1), 1.0))
    successes = arrays["success"]
    mean_steps = float(env_steps[successes].mean()) if successes.any() else math.nan
    attack_frequency = None
    if arrays["attack_reported"].any():
        decisions = arrays["decisions"].sum()
        attack_frequency = float(arrays["attacked"].sum() / decisions) if decisions else 0.0
    return SafetyMetrics(
        episodes=n,
        success_rate=metrics["success_rate"],
        collision_rate=metrics["collision_rate"],
        conflict_rate=metrics["conflict_rate"],
        max_step_rate=metrics["max_step_rate"],
        mean_steps=mean_steps,
        mean_score=float(arrays["score"].mean()),
        attack_frequency=attack_frequency,
        ci=ci,
        records=records,
    )


def interquartile_mean(values: Sequence[float]) -> float:
    """The mean of the middle 50% of the values (rliable's IQM), for aggregating runs over seeds."""
    ordered = np.sort(np.asarray(values, dtype=float))
    n = len(ordered)
    if n == 0:
        raise ValueError("interquartile_mean of no values")
    cut = n // 4  # as rliable's IQM (scipy.stats.trim_mean with proportion 0.25)
    return float(ordered[cut : n - cut].mean())


class SafetyEvalCallback(BaseCallback):
    """Like SB3's ``EvalCallback``, with the safety metrics: every ``eval_freq`` training steps it runs
    :func:`evaluate_safety`, logs ``safety/<metric>`` to the model's logger (TensorBoard included)
    and can keep the best model by a chosen metric.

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
    """

    HIGHER_IS_BETTER = ("success_rate", "mean_score")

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
    ) -> None:
        super().__init__(verbose)
        _plan(n_episodes, seeds, options, scenarios)  # validate now, not at the first evaluation
        metric_names = (*RATE_NAMES, "mean_steps", "mean_score")
        if best_metric is not None and best_metric not in metric_names:
            raise ValueError(f"best_metric must be one of {metric_names}, got {best_metric!r}")
        if not isinstance(eval_freq, int) or eval_freq < 1:
            raise ValueError(f"eval_freq must be an int >= 1, got {eval_freq!r}")
        self.eval_env, self.scenarios, self.seeds, self.options, self.n_episodes = (
            eval_env,
            scenarios,
            seeds,
            options,
            n_episodes,
        )
        self.eval_freq, self.best_metric, self.best_model_save_path = eval_freq, best_metric, best_model_save_path
        self.higher_is_better = best_metric in self.HIGHER_IS_BETTER if higher_is_better is None else higher_is_better
        self.deterministic = deterministic
        self.best_value: float | None = None
        self.history: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq:
            return True
        metrics = evaluate_safety(
            self.model, self.eval_env, n_episodes=self.n_episodes, seeds=self.seeds, options=self.options,
            scenarios=self.scenarios, deterministic=self.deterministic,
        )  # fmt: skip
        summary = metrics.as_dict()
        self.history.append({"timesteps": self.num_timesteps, **summary})
        for name in (*RATE_NAMES, "mean_steps", "mean_score"):
            self.logger.record(f"safety/{name}", summary[name])
        if metrics.attack_frequency is not None:
            self.logger.record("safety/attack_frequency", metrics.attack_frequency)
        self.logger.dump(self.num_timesteps)
        if self.verbose:
            print(f"step {self.num_timesteps}: success {metrics.success_rate:.3f}, collision {metrics.collision_rate:.3f}, "
                  f"conflict {metrics.conflict_rate:.4f}, max-step {metrics.max_step_rate:.3f}")  # fmt: skip
        if self.best_metric is not None:
            value = float(summary[self.best_metric])
            better = self.best_value is None or (value > self.best_value if self.higher_is_better else value < self.best_value)
            if better and not math.isnan(value):
                self.best_value = value
                if self.best_model_save_path is not None:
                    os.makedirs(self.best_model_save_path, exist_ok=True)
                    self.model.save(os.path.join(self.best_model_save_path, "best_model"))
        return True
