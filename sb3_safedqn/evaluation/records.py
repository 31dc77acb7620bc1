"""What one evaluation records: the outcome keys it reads, per-episode records, and the metrics.

Outcome keys (the paper's Table 1 metrics read them; each may be None where the env does not report it):

* ``collision_key``: the info flag of a collision, read at the last step of each episode;
* ``success_key``: the info flag of reaching the goal, read at the last step;
* ``conflict_key``: the info flag of a step in conflict, read at every step;
* ``safety_key``: the info key of the safety part of the reward (the reward-split protocol).
  Where no ``conflict_key`` is given, a step whose safety part is negative counts as a step in
  conflict.

Two optional keys refine the counts of an env that repeats each action: ``info["env_steps"]``
(env steps the decision took, 1 when absent) and ``info["conflict_steps"]`` (how many of them were
in conflict; when absent, a flagged decision counts all its env steps).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field
from typing import Any, SupportsFloat

import numpy as np

from sb3_safedqn.common.safety import SafetyRewardError

#: Env steps a decision took, for envs that repeat actions (1 when absent).
ENV_STEPS_KEY = "env_steps"
#: Env steps of a decision that were in conflict (when absent, a flagged decision counts all its env steps).
CONFLICT_STEPS_KEY = "conflict_steps"

RATE_NAMES = ("success_rate", "collision_rate", "conflict_rate", "max_step_rate")
METRIC_NAMES = (*RATE_NAMES, "mean_steps", "mean_score")
#: Metrics where a larger value is better; for every other metric of METRIC_NAMES a smaller one is.
HIGHER_IS_BETTER = ("success_rate", "mean_score")


@dataclass(frozen=True)
class OutcomeKeys:
    """The info keys an evaluation reads; None where the env does not report that outcome.

    :param collision: info flag of a collision (last step of an episode).
    :param success: info flag of success (last step of an episode).
    :param conflict: info flag of a step in conflict (every step).
    :param safety: info key of the safety part of the reward; used for the conflict rate when
        ``conflict`` is None (a step with a negative safety part is in conflict).
    """

    collision: str | None = "is_collision"
    success: str | None = "is_success"
    conflict: str | None = "is_conflict"
    safety: str | None = None

    def __post_init__(self) -> None:
        for name in ("collision", "success", "conflict", "safety"):
            key = getattr(self, name)
            if key is not None and (not isinstance(key, str) or not key):
                raise ValueError(f"{name}_key must be an info key (a non-empty str) or None, got {key!r}")

    @property
    def reports_conflicts(self) -> bool:
        return self.conflict is not None or self.safety is not None


#: The outcome keys an evaluation reads unless told otherwise (FreeFlight's, and Gymnasium's ``is_success``).
DEFAULT_KEYS = OutcomeKeys()
#: Decisions after which an evaluated episode that has not ended is an error (an env without a time limit).
MAX_EPISODE_STEPS = 100_000


class EpisodeTally:
    """Accumulates one episode, step by step, as the keys say."""

    __slots__ = ("keys", "decisions", "score", "env_steps", "conflict_steps", "attacked", "attack_reported", "outcome")

    def __init__(self, keys: OutcomeKeys) -> None:
        self.keys = keys
        self.decisions = 0
        self.score = 0.0
        self.env_steps = 0
        self.conflict_steps = 0
        self.attacked = 0
        self.attack_reported = False
        self.outcome: tuple[bool | None, bool | None, bool] = (None, None, False)

    def add_step(self, reward: SupportsFloat, info: dict[str, Any]) -> None:
        self.decisions += 1
        self.score += float(reward)
        steps = int(info.get(ENV_STEPS_KEY, 1))
        self.env_steps += steps
        keys = self.keys
        if keys.reports_conflicts:
            # The flag is read even where the env counts conflict steps, so that a wrong key is caught.
            flagged = self._in_conflict(info)
            self.conflict_steps += int(info[CONFLICT_STEPS_KEY]) if CONFLICT_STEPS_KEY in info else steps * flagged
        attack = info.get("attack")
        if isinstance(attack, dict):
            self.attack_reported = True
            self.attacked += int(bool(attack.get("attacked")))

    def _in_conflict(self, info: dict[str, Any]) -> bool:
        keys = self.keys
        if keys.conflict is not None:
            return bool(_read(info, keys.conflict, "conflict_key"))
        assert keys.safety is not None
        value = _read(info, keys.safety, "safety_key")
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
            raise SafetyRewardError(f"info[{keys.safety!r}] must be a finite real number, got {value!r}")
        return float(value) < 0

    def finish(self, info: dict[str, Any], truncated: bool) -> None:
        """Read the episode's outcome from its last step's info."""
        keys = self.keys
        collision = None if keys.collision is None else bool(_read(info, keys.collision, "collision_key"))
        success = None if keys.success is None else bool(_read(info, keys.success, "success_key"))
        self.outcome = (collision, success, bool(truncated) and not (collision or success))


def _read(info: dict[str, Any], key: str, parameter: str) -> Any:
    try:
        return info[key]
    except KeyError:
        raise KeyError(
            f"the env's info has no {key!r} ({parameter}); keys present: {sorted(info)}. "
            f"Pass {parameter}=<the env's key>, or {parameter}=None if the env does not report it."
        ) from None


@dataclass
class EpisodeRecords:
    """Per-episode outcomes, in scenario order. ``collision``, ``success`` and ``conflict_steps`` hold
    None for every episode where the evaluation's keys did not report that outcome."""

    seeds: list[int | None] = field(default_factory=list)
    collision: list[bool | None] = field(default_factory=list)
    success: list[bool | None] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)
    env_steps: list[int] = field(default_factory=list)
    conflict_steps: list[int | None] = field(default_factory=list)
    score: list[float] = field(default_factory=list)
    decisions: list[int] = field(default_factory=list)
    attacked: list[int] = field(default_factory=list)
    attack_reported: list[bool] = field(default_factory=list)

    def append(self, seed: int | None, episode: EpisodeTally) -> None:
        collision, success, truncated = episode.outcome
        self.seeds.append(seed)
        self.collision.append(collision)
        self.success.append(success)
        self.truncated.append(truncated)
        self.env_steps.append(episode.env_steps)
        self.conflict_steps.append(episode.conflict_steps if episode.keys.reports_conflicts else None)
        self.score.append(episode.score)
        self.decisions.append(episode.decisions)
        self.attacked.append(episode.attacked)
        self.attack_reported.append(episode.attack_reported)

    def arrays(self) -> dict[str, np.ndarray | None]:
        """Every field but ``seeds`` as an array; None for an outcome that no episode reported.

        :raises ValueError: when some episodes report an outcome and others do not (records pooled
            from evaluations with different keys).
        """
        out: dict[str, np.ndarray | None] = {}
        for name, values in asdict(self).items():
            if name == "seeds":
                continue
            missing = sum(value is None for value in values)
            if missing and missing < len(values):
                raise ValueError(
                    f"{missing} of {len(values)} episodes have no {name!r} outcome: pool only records of "
                    "evaluations that used the same outcome keys"
                )
            out[name] = None if missing else np.asarray(values)
        return out


@dataclass
class SafetyMetrics:
    """The Table 1 metrics of one evaluation. Rates are fractions in [0, 1], or None where the
    outcome keys did not report them (printed as "not reported"); ``ci`` holds 95% bootstrap
    intervals of the reported rates (empty with ``n_bootstrap=0``)."""

    episodes: int
    success_rate: float | None
    collision_rate: float | None
    conflict_rate: float | None
    max_step_rate: float
    #: env steps to the goal over successful episodes (nan when none succeeded, None when success is not reported)
    mean_steps: float | None
    mean_score: float
    attack_frequency: float | None
    ci: dict[str, tuple[float, float]]
    records: EpisodeRecords
    #: decisions certified robust at ``evaluate_safety``'s ``certify_epsilon`` / decisions (None: not asked)
    certified_rate: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (without the per-episode records); ``certified_rate`` only when it was measured."""
        out = {name: getattr(self, name) for name in ("episodes", *RATE_NAMES, "mean_steps", "mean_score", "attack_frequency")}
        out["ci"] = {name: list(interval) for name, interval in self.ci.items()}
        if self.certified_rate is not None:
            out["certified_rate"] = self.certified_rate
        return out

    def __str__(self) -> str:
        def pct(name: str) -> str:
            value = getattr(self, name)
            if value is None:
                return "not reported"
            if name not in self.ci:
                return f"{100 * value:.2f}%"
            low, high = self.ci[name]
            return f"{100 * value:.2f}% [{100 * low:.2f}, {100 * high:.2f}]"

        steps = "not reported" if self.mean_steps is None else f"{self.mean_steps:.1f} (env steps to the goal)"
        lines = [
            f"episodes        {self.episodes}",
            f"success rate    {pct('success_rate')}",
            f"collision rate  {pct('collision_rate')}",
            f"conflict rate   {pct('conflict_rate')}",
            f"max-step rate   {pct('max_step_rate')}",
            f"mean steps      {steps}",
            f"mean score      {self.mean_score:.3f}",
        ]
        if self.attack_frequency is not None:
            lines.append(f"attack freq.    {100 * self.attack_frequency:.2f}%")
        if self.certified_rate is not None:
            lines.append(f"certified       {100 * self.certified_rate:.2f}% of decisions")
        return "\n".join(lines)
