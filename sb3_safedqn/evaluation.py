"""Safety evaluation: the paper's Table 1 metrics, with bootstrap confidence intervals, on paired scenarios.

Metric definitions (DESIGN.md, "Metrics"):

* collision rate: episodes that ended in a collision / episodes;
* conflict rate: env steps in conflict / env steps, over all episodes (``info["conflict_steps"]`` and
  ``info["env_steps"]`` when the env reports them, otherwise decisions with ``is_conflict`` / decisions);
* max-step rate: episodes truncated at the step limit / episodes;
* mean steps: env steps to the goal, over successful episodes;
* mean score: mean total reward per episode;
* success rate: episodes that reached the goal / episodes;
* attack frequency: attacked decisions / decisions (under a :class:`~sb3_safedqn.attacks.VecAttack`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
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
        if isinstance(attack, dict) and attack.get("attacked"):
            self.attacked += 1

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
    if isinstance(env, VecEnv):
        records = _run_vec(model, env, plan, deterministic)
    else:
        records = _run_single(model, env, plan, deterministic)
    return summarize(records, is_attacked=_is_attack_env(env), n_bootstrap=n_bootstrap, ci_seed=ci_seed)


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
            actions, _ = model.predict(obs, deterministic=deterministic)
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


def _is_attack_env(env: Any) -> bool:
    while env is not None:
        if type(env).__name__ == "VecAttack":
            return True
        env = getattr(env, "venv", None)
    return False


def summarize(records: EpisodeRecords, is_attacked: bool = False, n_bootstrap: int = 2000, ci_seed: int = 0) -> SafetyMetrics:
    """Metrics and bootstrap intervals from per-episode records (resampling episodes with replacement)."""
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
    if is_attacked:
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
