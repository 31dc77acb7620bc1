"""evaluate_safety: play a plan of scenarios and record every episode, in one step loop.

The loop is the same for every env; what differs is how the plan's scenarios are dealt out to
the env's rows (a "dealer"):

* a Gymnasium env: one row, reset with each scenario in turn;
* a VecEnv whose base is a :class:`~sb3_safedqn.evaluation.ScenarioQueue`: the queue holds the
  whole plan, and every sub-env starts the next scenario as soon as it finishes one;
* any other VecEnv: rounds of up to ``num_envs`` scenarios. SB3 VecEnvs reset a finished sub-env
  by themselves, without a seed, so a round seeds every sub-env through the public
  ``VecEnv.seed(s)`` (sub-env ``i`` gets ``s + i``), resets, plays until every sub-env has
  finished its scenario, and ignores what the finished ones did meanwhile. Sub-env ``i`` of a
  round therefore plays the scenario with seed ``s + i``: the plan is played in order of its
  seeds, in windows of ``num_envs`` seeds, and recorded in plan order. Consecutive seeds fill
  every round; seeds further apart than ``num_envs`` play one per round. Unseeded plans play in
  plan order.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sb3_safedqn._checks import check_bool, check_integer, check_real
from sb3_safedqn.evaluation.protocols import CleanDecisions, Predictor, Scenario, ScenarioQueue
from sb3_safedqn.evaluation.records import (
    DEFAULT_KEYS,
    MAX_EPISODE_STEPS,
    EpisodeRecords,
    EpisodeTally,
    OutcomeKeys,
    SafetyMetrics,
)
from sb3_safedqn.evaluation.statistics import summarize

Plan = list[tuple[int | None, dict[str, Any] | None]]
#: (observations, rewards, dones, truncated, infos), one entry per row: lists or tuples, or a VecEnv's arrays.
StepResult = tuple[
    Any,
    Sequence[SupportsFloat] | np.ndarray,
    Sequence[bool] | np.ndarray,
    Sequence[bool] | np.ndarray,
    Sequence[dict[str, Any]],
]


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
    *,
    collision_key: str | None = DEFAULT_KEYS.collision,
    success_key: str | None = DEFAULT_KEYS.success,
    conflict_key: str | None = DEFAULT_KEYS.conflict,
    safety_key: str | None = DEFAULT_KEYS.safety,
    max_episode_steps: int | None = MAX_EPISODE_STEPS,
    certify_epsilon: float | None = None,
    certify_method: str = "ibp",
    certify_part: str = "decision",
    certify_every: int = 1,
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
    :param n_bootstrap: bootstrap resamples for the confidence intervals; 0 computes none
        (``metrics.ci`` is then empty).
    :param ci_seed: seed of the bootstrap.
    :param collision_key: info flag of a collision, read at the last step of each episode; None
        where the env reports none (the collision rate is then None, "not reported").
    :param success_key: info flag of success, read at the last step; None where the env reports none.
    :param conflict_key: info flag of a step in conflict, read at every step; None where the env
        reports none.
    :param safety_key: info key of the safety part of the reward (<= 0). With ``conflict_key=None``,
        a step whose safety part is negative counts as a step in conflict. Without either, the
        conflict rate is None.
    :param max_episode_steps: decisions after which an episode that has not ended raises a
        ``RuntimeError`` (an env without a time limit would otherwise never return); None: no guard.
    :param certify_epsilon: also certify every decision at this l-inf radius
        (:func:`sb3_safedqn.robust.certify`, on the observations the model acted on, within the
        bounds of the observations it sees) and report ``certified_rate``, the fraction of the
        evaluated decisions certified. The model must be one ``certify`` covers (a DQN-like model
        with an MLP policy). None (default): not measured.
    :param certify_method: the bounds of ``certify``: ``"ibp"`` (default) or ``"crown"`` (tighter, and
        about 25x costlier per decision).
    :param certify_part: ``certify``'s ``part``: ``"decision"`` (the action cannot change) or, for a
        SafeDQN, ``"safety"`` (the action cannot leave the safe set).
    :param certify_every: certify the decisions of every ``certify_every``-th step only (all the rows
        that play a scenario then), a sample that makes CROWN affordable on long evaluations.
    """
    if not isinstance(model, Predictor):
        raise TypeError(f"model must have SB3's predict(observation, ...), got {type(model).__name__}")
    if not isinstance(env, (gym.Env, VecEnv)):
        raise TypeError(f"env must be a Gymnasium env or an SB3 VecEnv, got {type(env).__name__}")
    deterministic = check_bool(deterministic, "deterministic")
    keys = OutcomeKeys(collision_key, success_key, conflict_key, safety_key)
    guard = None if max_episode_steps is None else check_integer(max_episode_steps, "max_episode_steps", minimum=1)
    check_integer(n_bootstrap, "n_bootstrap", minimum=0)
    check_integer(ci_seed, "ci_seed", minimum=0)
    if certify_epsilon is not None:
        certify_epsilon = check_real(certify_epsilon, "certify_epsilon", low=0.0, meaning="an l-inf radius")
    check_integer(certify_every, "certify_every", minimum=1)
    plan = make_plan(n_episodes, seeds, options, scenarios)
    dealer: _Dealer
    if isinstance(env, VecEnv):
        base = env.unwrapped
        dealer = _QueueDealer(env, base, plan) if isinstance(base, ScenarioQueue) else _RoundsDealer(env, plan)
        decide = _batch_decisions(model, env, deterministic)
    else:
        dealer = _SingleEnvDealer(env, plan)

        def decide(obs: Any) -> Any:
            return model.predict(obs, deterministic=deterministic)[0]

    counter = None
    if certify_epsilon is not None:
        counter = _CertifiedDecisions(model, env, dealer, certify_epsilon, certify_method, certify_part, certify_every)
        decide = counter.wrap(decide)
    records = play(dealer, decide, plan, keys, guard)
    metrics = summarize(records, n_bootstrap=n_bootstrap, ci_seed=ci_seed)
    return metrics if counter is None else dataclasses.replace(metrics, certified_rate=counter.rate)


class _CertifiedDecisions:
    """Certifies the decisions of the rows that play a scenario of the plan, and counts them."""

    def __init__(self, model: Any, env: gym.Env | VecEnv, dealer: _Dealer, epsilon: float, method: str = "ibp",
                 part: str = "decision", every: int = 1) -> None:  # fmt: skip
        from sb3_safedqn.robust import DecisionBounds  # where used: evaluation needs the robust package only here
        from sb3_safedqn.robust.crown import check_method

        self.model, self.dealer, self.epsilon = model, dealer, epsilon
        self.method, self.part, self.every = check_method(method), part, every
        self.env = env if isinstance(env, VecEnv) else None
        self.decision = DecisionBounds(model)
        self.decision.check_part(part)
        self.decisions = self.certified = self.steps = 0

    def wrap(self, decide: Callable[[Any], Any]) -> Callable[[Any], Any]:
        from sb3_safedqn.robust import certify

        def certified_decide(obs: Any) -> Any:
            rows = [i for i, index in enumerate(self.dealer.playing) if index is not None]
            self.steps += 1
            if rows and (self.steps - 1) % self.every == 0:
                batch = np.asarray(obs)[None] if self.env is None else np.asarray(obs)[rows]
                certified = certify(self.model, batch, self.epsilon, env=self.env, decision=self.decision, method=self.method,
                                    part=self.part)  # fmt: skip
                self.decisions += len(batch)
                self.certified += int(certified.sum())
            return decide(obs)

        return certified_decide

    @property
    def rate(self) -> float:
        return self.certified / self.decisions if self.decisions else 0.0


def make_plan(
    n_episodes: int | None,
    seeds: Sequence[int] | None,
    options: dict[str, Any] | None,
    scenarios: Sequence[Scenario] | None,
) -> Plan:
    """The ``(seed, options)`` of every episode, from exactly one of ``n_episodes``, ``seeds`` or ``scenarios``."""
    given = sum(x is not None for x in (n_episodes, seeds, scenarios))
    if given != 1:
        raise ValueError("pass exactly one of n_episodes, seeds or scenarios")
    _check_options(options, "options")
    if scenarios is not None:
        if options is not None:
            raise ValueError("options go inside scenarios as (seed, options) pairs")
        plan: Plan = [_scenario(scenario) for scenario in _sequence(scenarios, "scenarios", "(seed, options) pairs")]
    elif seeds is not None:
        plan = [(check_integer(seed, "a seed"), options) for seed in _sequence(seeds, "seeds", "ints")]
    else:
        plan = [(None, options)] * check_integer(n_episodes, "n_episodes", minimum=1)
    if not plan:
        raise ValueError("no episodes to evaluate: the seeds or scenarios are empty")
    return plan


def _sequence(values: Any, name: str, items: str) -> list[Any]:
    if isinstance(values, (str, bytes, dict)) or not isinstance(values, Iterable):
        raise TypeError(f"{name} must be a sequence of {items}, got {type(values).__name__}: {values!r}")
    return list(values)


def _check_options(options: Any, name: str) -> None:
    if options is not None and not isinstance(options, Mapping):
        raise TypeError(f"{name} must be a dict of reset options or None, got {type(options).__name__}: {options!r}")


def _scenario(scenario: Any) -> tuple[int, dict[str, Any] | None]:
    if isinstance(scenario, (str, bytes)) or not isinstance(scenario, Sequence) or len(scenario) != 2:
        raise TypeError(f"a scenario must be a (seed, options) pair, got {scenario!r}")
    seed, options = scenario
    _check_options(options, "a scenario's options")
    return check_integer(seed, "a scenario's seed"), options


def play(
    dealer: _Dealer, decide: Callable[[Any], Any], plan: Plan, keys: OutcomeKeys, max_episode_steps: int | None
) -> EpisodeRecords:
    """The step loop: decide on the rows' observations, step, tally the rows that play a scenario of the plan."""
    results: list[EpisodeTally | None] = [None] * len(plan)
    remaining = len(plan)
    try:
        obs = dealer.reset()
        tallies = [EpisodeTally(keys) for _ in range(dealer.rows)]
        playing = list(dealer.playing)
        while remaining:
            obs, rewards, dones, truncated, infos = dealer.step(decide(obs))
            for i, index in enumerate(playing):
                if index is None:
                    continue
                tally = tallies[i]
                tally.add_step(rewards[i], infos[i])
                if dones[i]:
                    tally.finish(infos[i], truncated[i])
                    results[index] = tally
                    tallies[i] = EpisodeTally(keys)
                    remaining -= 1
                elif max_episode_steps is not None and tally.decisions >= max_episode_steps:
                    seed, options = plan[index]
                    raise RuntimeError(
                        f"the episode of scenario {index} (seed {seed}, options {options}) did not end after "
                        f"{max_episode_steps} decisions (max_episode_steps). Give the env a time limit "
                        "(gymnasium.wrappers.TimeLimit, or gym.make(..., max_episode_steps=N)), or raise max_episode_steps."
                    )
            playing = list(dealer.playing)
    finally:
        dealer.close()
    records = EpisodeRecords()
    for (seed, _), result in zip(plan, results, strict=True):
        assert result is not None
        records.append(seed, result)
    return records


def _batch_decisions(model: Predictor, venv: VecEnv, deterministic: bool) -> Callable[[np.ndarray], np.ndarray]:
    # Under an attack on this very model, the attack already knows the clean decisions of the rows it left alone.
    if isinstance(venv, CleanDecisions) and venv.model is model:

        def cached(obs: np.ndarray) -> np.ndarray:
            return venv.model_actions(obs, deterministic=deterministic)

        return cached

    def predicted(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=deterministic)[0]

    return predicted


# ----------------------------------------------------------------------------- dealers
class _Dealer:
    """Deals the plan's scenarios out to the env's rows. ``playing[i]`` is the plan index of the
    scenario row ``i`` plays now, or None when its steps do not count."""

    rows: int
    playing: list[int | None]

    def reset(self) -> Any:
        raise NotImplementedError

    def step(self, actions: Any) -> StepResult:
        raise NotImplementedError

    def close(self) -> None:
        """Leave the env as evaluation found it (nothing to do by default)."""


class _SingleEnvDealer(_Dealer):
    """A Gymnasium env: the scenarios one after another. Observations and actions stay unbatched."""

    def __init__(self, env: gym.Env, plan: Plan) -> None:
        self.env, self.plan, self.rows, self.next = env, plan, 1, 0
        self.playing = [None]

    def _start_next(self) -> Any:
        seed, options = self.plan[self.next]
        self.playing = [self.next]
        self.next += 1
        return self.env.reset(seed=seed, options=options)[0]

    def reset(self) -> Any:
        return self._start_next()

    def step(self, actions: Any) -> StepResult:
        obs, reward, terminated, truncated, info = self.env.step(actions)
        done = bool(terminated or truncated)
        if done:
            if self.next < len(self.plan):
                obs = self._start_next()
            else:
                self.playing = [None]
        return obs, (reward,), (done,), (bool(truncated),), (info,)


class _QueueDealer(_Dealer):
    """A VecEnv over a ScenarioQueue: the whole plan is queued, tagged with its plan indices."""

    def __init__(self, venv: VecEnv, queue: ScenarioQueue, plan: Plan) -> None:
        self.venv, self.queue, self.plan, self.rows = venv, queue, plan, venv.num_envs
        self.playing = [None] * self.rows

    def reset(self) -> Any:
        self.queue.clear_queue()
        self.queue.queue_scenarios(self.plan, tags=range(len(self.plan)))
        obs = self.venv.reset()
        self.playing = list(self.queue.episode_tags)
        return obs

    def step(self, actions: Any) -> StepResult:
        obs, rewards, dones, infos = self.venv.step(actions)
        self.playing = list(self.queue.episode_tags)
        return obs, rewards, dones, [info.get("TimeLimit.truncated", False) for info in infos], infos

    def close(self) -> None:
        self.queue.clear_queue()


class _RoundsDealer(_Dealer):
    """Any other VecEnv: rounds whose seeds ``VecEnv.seed(base)`` can give (row ``i`` gets ``base + i``)."""

    def __init__(self, venv: VecEnv, plan: Plan) -> None:
        self.venv, self.plan, self.rows = venv, plan, venv.num_envs
        self.rounds = seed_rounds([seed for seed, _ in plan], self.rows)
        self.next = 0
        self.playing = [None] * self.rows

    def _start_next_round(self) -> Any:
        base, rows = self.rounds[self.next]
        self.next += 1
        if base is not None:
            self.venv.seed(base)
        self.venv.set_options([{} if index is None else self.plan[index][1] or {} for index in rows])
        self.playing = list(rows)
        return self.venv.reset()

    def reset(self) -> Any:
        return self._start_next_round()

    def step(self, actions: Any) -> StepResult:
        obs, rewards, dones, infos = self.venv.step(actions)
        truncated = [info.get("TimeLimit.truncated", False) for info in infos]
        self.playing = [None if done else index for index, done in zip(self.playing, dones, strict=True)]
        if all(index is None for index in self.playing) and self.next < len(self.rounds):
            obs = self._start_next_round()
        return obs, rewards, dones, truncated, infos


def seed_rounds(seeds: Sequence[int | None], size: int) -> list[tuple[int | None, list[int | None]]]:
    """The plan in rounds of ``size`` rows that ``VecEnv.seed(base)`` can seed: ``(base, rows)``,
    where ``rows[i]`` is the plan index of a scenario with seed ``base + i``, or None (an idle row).

    Unseeded plans (every seed None) fill the rows in plan order, with base None. Seeded plans are
    taken in order of their seeds: each round's base is the smallest seed left, so consecutive
    seeds fill every row, and seeds further apart than ``size`` get a round each.
    """
    if all(seed is None for seed in seeds):
        return [
            (None, [index if index < len(seeds) else None for index in range(start, start + size)])
            for start in range(0, len(seeds), size)
        ]
    waiting: dict[int, list[int]] = {}
    for index, seed in enumerate(seeds):
        assert seed is not None, "a plan is either seeded or not"
        waiting.setdefault(seed, []).append(index)
    for indices in waiting.values():
        indices.reverse()  # pop() then takes duplicates in plan order
    ordered = sorted(waiting)
    rounds: list[tuple[int | None, list[int | None]]] = []
    position = 0
    while position < len(ordered):
        base = ordered[position]
        if not waiting[base]:
            position += 1
            continue
        rounds.append((base, [waiting[base + i].pop() if waiting.get(base + i) else None for i in range(size)]))
    return rounds
