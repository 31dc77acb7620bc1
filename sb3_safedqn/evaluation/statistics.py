"""Statistics: the metrics of one evaluation with bootstrap intervals over episodes, and, across
seeds, rliable's interquartile means, stratified bootstrap intervals and probability of improvement,
with an exact permutation test of per-seed scores for significance.

The cross-seed part needs the optional extra ``stats`` (``pip install "sb3-safedqn[stats]"``); it
is imported on first use.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from sb3_safedqn._checks import check_integer, check_real
from sb3_safedqn.evaluation.records import HIGHER_IS_BETTER, METRIC_NAMES, EpisodeRecords, SafetyMetrics


# ----------------------------------------------------------------------------- one evaluation
def summarize(records: EpisodeRecords, n_bootstrap: int = 2000, ci_seed: int = 0) -> SafetyMetrics:
    """Metrics and bootstrap intervals from per-episode records (resampling episodes with replacement).

    A rate whose outcome the records do not hold is None. The attack frequency is reported when
    the episodes' infos carried ``info["attack"]`` records.

    :param records: per-episode records, for instance pooled over seeds.
    :param n_bootstrap: resamples for the 95% intervals; 0 computes none (``ci`` is empty).
    :param ci_seed: seed of the bootstrap.
    """
    n_bootstrap = check_integer(n_bootstrap, "n_bootstrap", minimum=0)
    check_integer(ci_seed, "ci_seed", minimum=0)
    arrays = records.arrays()

    def reported(name: str) -> np.ndarray:
        """A field that every episode records (only the outcomes may be None)."""
        values = arrays[name]
        if values is None:
            raise ValueError(f"the records hold no {name!r}: every episode records it")
        return values

    n = len(records.score)
    if n == 0:
        raise ValueError("no episodes were recorded")
    rng = np.random.default_rng(ci_seed)
    resamples = rng.integers(0, n, size=(n_bootstrap, n)) if n_bootstrap else None

    def interval(values: np.ndarray) -> tuple[float, float]:
        low, high = np.percentile(values, [2.5, 97.5])
        return float(low), float(high)

    env_steps = reported("env_steps").astype(float)
    per_episode_rates = {
        name: None if values is None else values.astype(float)
        for name, values in (("success_rate", arrays["success"]), ("collision_rate", arrays["collision"]),
                             ("max_step_rate", arrays["truncated"]))
    }  # fmt: skip
    rates: dict[str, float | None] = {}
    ci: dict[str, tuple[float, float]] = {}
    for name, values in per_episode_rates.items():
        rates[name] = None if values is None else float(values.mean())
        if values is not None and resamples is not None:
            ci[name] = interval(values[resamples].mean(axis=1))
    conflict = arrays["conflict_steps"]
    rates["conflict_rate"] = None
    if conflict is not None:
        conflict = conflict.astype(float)
        rates["conflict_rate"] = float(conflict.sum() / max(env_steps.sum(), 1.0))
        if resamples is not None:
            ci["conflict_rate"] = interval(conflict[resamples].sum(axis=1) / np.maximum(env_steps[resamples].sum(axis=1), 1.0))
    successes = arrays["success"]
    mean_steps = None
    if successes is not None:
        successes = successes.astype(bool)
        mean_steps = float(env_steps[successes].mean()) if successes.any() else math.nan
    attack_frequency = None
    if reported("attack_reported").any():
        decisions = reported("decisions").sum()
        attack_frequency = float(reported("attacked").sum() / decisions) if decisions else 0.0
    return SafetyMetrics(
        episodes=n,
        success_rate=rates["success_rate"],
        collision_rate=rates["collision_rate"],
        conflict_rate=rates["conflict_rate"],
        max_step_rate=float(rates["max_step_rate"]),  # type: ignore[arg-type]
        mean_steps=mean_steps,
        mean_score=float(reported("score").mean()),
        attack_frequency=attack_frequency,
        ci=ci,
        records=records,
    )


# ----------------------------------------------------------------------------- across seeds (rliable)
def _rliable() -> tuple[ModuleType, ModuleType]:
    try:
        from rliable import library, metrics
    except ImportError as error:
        raise ImportError(
            f"cross-seed statistics use rliable, which is not installed ({error}); "
            'install it with pip install "sb3-safedqn[stats]"'
        ) from error
    return library, metrics


def interquartile_mean(values: Sequence[float]) -> float:
    """The mean of the middle 50% of the values: rliable's IQM (``rliable.metrics.aggregate_iqm``,
    a 25% trimmed mean), for aggregating runs over seeds. Needs the ``stats`` extra.

    :param values: one value per run.
    """
    array = np.asarray(values, dtype=float)
    if array.size == 0:
        raise ValueError("interquartile_mean of no values")
    return float(_rliable()[1].aggregate_iqm(array.reshape(len(array), -1)))


@dataclass(frozen=True)
class Estimate:
    """A point estimate and its confidence interval."""

    value: float
    low: float
    high: float

    def __str__(self) -> str:
        return f"{self.value:.4g} [{self.low:.4g}, {self.high:.4g}]"


#: The significance level of the permutation tests.
ALPHA = 0.05
#: Above this many splits of the runs into two groups, the permutation test samples splits instead of
#: enumerating them all.
MAX_EXACT_SPLITS = 200_000


@dataclass(frozen=True)
class PermutationTest:
    """A permutation test of the difference between two models' mean per-seed scores.

    Under the null hypothesis the runs of both models are exchangeable: every split of the pooled
    runs into groups of the two sizes is equally likely. ``p_better`` is the share of splits whose
    difference is at least the observed one (``model`` better, one-sided), ``p_worse`` the share at
    most it. With few runs every split is enumerated (``exact``); otherwise ``splits`` random splits
    are drawn, and the p-values are (count + 1) / (splits + 1).

    :param difference: mean(model) - mean(baseline), signed so that positive is better.
    :param p_better: one-sided p-value of "model is better".
    :param p_worse: one-sided p-value of "baseline is better".
    :param splits: splits enumerated or sampled.
    :param exact: all splits enumerated.
    :param smallest_p: the smallest one-sided p-value the run counts allow (1 / C(n + m, n) when exact):
        with 3 runs against 3 it is 0.05, with 2 against 2 it is 1/6, so no difference can be significant.
    """

    difference: float
    p_better: float
    p_worse: float
    splits: int
    exact: bool
    smallest_p: float

    @property
    def p_two_sided(self) -> float:
        """Twice the smaller one-sided p-value (at most 1): a difference in either direction."""
        return min(1.0, 2 * min(self.p_better, self.p_worse))

    def testable(self, alpha: float = ALPHA, two_sided: bool = True) -> bool:
        """Whether the run counts allow a p-value below ``alpha`` at all."""
        return (2 * self.smallest_p if two_sided else self.smallest_p) < alpha


def permutation_test(
    model: Sequence[float] | np.ndarray,
    baseline: Sequence[float] | np.ndarray,
    higher_is_better: bool = True,
    max_exact_splits: int = MAX_EXACT_SPLITS,
    seed: int = 0,
) -> PermutationTest:
    """The exact permutation test of a difference in mean per-seed score (:class:`PermutationTest`).

    :param model: one score per run (seed) of the model; a (runs, tasks) array is averaged over tasks.
    :param baseline: the same for the baseline.
    :param higher_is_better: the direction of "better".
    :param max_exact_splits: enumerate every split up to this many, sample this many above it.
    :param seed: seed of the sampled splits.
    """
    x, y = (_run_scores(values, name) for values, name in ((model, "model"), (baseline, "baseline")))
    check_integer(max_exact_splits, "max_exact_splits", minimum=1)
    sign = 1.0 if higher_is_better else -1.0
    pooled = sign * np.concatenate([x, y])
    n, total = len(x), len(x) + len(y)
    observed = pooled[:n].mean() - pooled[n:].mean()
    count = math.comb(total, n)
    if count <= max_exact_splits:
        chosen = np.zeros((count, total), dtype=bool)
        for row, group in enumerate(itertools.combinations(range(total), n)):
            chosen[row, list(group)] = True
    else:
        rng = np.random.default_rng(seed)
        order = np.argsort(rng.random((max_exact_splits, total)), axis=1)
        chosen = np.zeros((max_exact_splits, total), dtype=bool)
        np.put_along_axis(chosen, order[:, :n], True, axis=1)
    sums = chosen @ pooled
    differences = sums / n - (pooled.sum() - sums) / (total - n)
    # A float tolerance, so that a split with the observed difference counts as at least as extreme.
    tolerance = 1e-12 * max(1.0, float(np.abs(pooled).max()))
    at_least, at_most = int((differences >= observed - tolerance).sum()), int((differences <= observed + tolerance).sum())
    if count <= max_exact_splits:
        return PermutationTest(float(observed), at_least / count, at_most / count, count, True, 1 / count)
    splits = max_exact_splits
    return PermutationTest(
        float(observed), (at_least + 1) / (splits + 1), (at_most + 1) / (splits + 1), splits, False, 1 / (splits + 1)
    )


def _run_scores(values: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim == 2:
        array = array.mean(axis=1)
    if array.ndim != 1 or len(array) == 0 or not np.isfinite(array).all():
        raise ValueError(f"{name} needs one finite score per run (shape (runs,) or (runs, tasks)), got {np.asarray(values)!r}")
    return array


@dataclass(frozen=True)
class Improvement:
    """The probability that ``model`` does better than ``baseline`` on ``metric``, across seeds:
    P(X > Y) + P(X = Y) / 2 for a run X of ``model`` and a run Y of ``baseline`` (rliable's
    probability of improvement, the Mann-Whitney U statistic over the product of the run counts),
    where "better" is "lower" unless ``higher_is_better``, with rliable's stratified-bootstrap interval
    over seeds. ``runs`` counts the runs (seeds) of ``model`` and of ``baseline``.

    Significance is the exact permutation test's (``test``, :func:`permutation_test`), not the
    bootstrap interval's: with complete separation of a few seeds the interval collapses to
    [1.00, 1.00] although, with 3 seeds against 3, no test can reach p < 0.05. A difference is
    significant when the test's two-sided p-value is below :data:`ALPHA`; a claim stated in advance
    in one direction reads the one-sided ``test.p_better``."""

    model: str
    baseline: str
    metric: str
    higher_is_better: bool
    probability: Estimate
    runs: tuple[int, int]
    test: PermutationTest

    @property
    def testable(self) -> bool:
        """Whether the run counts allow a two-sided p-value below :data:`ALPHA` at all (5 seeds against 5 do,
        3 against 3 do not)."""
        return self.test.testable(ALPHA)

    @property
    def significant(self) -> bool:
        """The permutation test's two-sided p-value is below :data:`ALPHA`: one of the two is better."""
        return self.test.p_two_sided < ALPHA

    @property
    def verdict(self) -> str:
        """``"<model> better"``, ``"<baseline> better"``, ``"not significant"`` or ``"not testable at 5%"``."""
        if self.significant:
            return f"{self.model if self.test.difference > 0 else self.baseline} better"
        return "not significant" if self.testable else f"not testable at {100 * ALPHA:g}%"

    def __str__(self) -> str:
        direction = "higher" if self.higher_is_better else "lower"
        claim = f"P({self.model} better than {self.baseline} on {self.metric}, {direction} is better)"
        test = f"permutation p = {self.test.p_two_sided:.3g} (two-sided, {self.runs[0]} vs {self.runs[1]} seeds)"
        return f"{claim} = {self.probability} over seeds; {test}: {self.verdict}"


@dataclass
class CrossSeedStatistics:
    """What :func:`cross_seed_statistics` returns.

    ``per_seed[model][metric]``: the values, shape (runs, tasks); ``iqm[model][metric]``: the IQM
    with its stratified bootstrap interval; ``improvements``: one entry per (comparison, metric).
    """

    per_seed: dict[str, dict[str, np.ndarray]]
    iqm: dict[str, dict[str, Estimate]]
    improvements: list[Improvement]
    confidence: float
    reps: int

    def improvement(self, model: str, baseline: str, metric: str) -> Improvement:
        """The entry of ``improvements`` for one comparison and metric."""
        for entry in self.improvements:
            if (entry.model, entry.baseline, entry.metric) == (model, baseline, metric):
                return entry
        raise KeyError(f"no comparison of {model!r} with {baseline!r} on {metric!r}")

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "confidence": self.confidence,
            "reps": self.reps,
            "per_seed": {m: {k: v.tolist() for k, v in metrics.items()} for m, metrics in self.per_seed.items()},
            "iqm": {m: {k: [e.value, e.low, e.high] for k, e in metrics.items()} for m, metrics in self.iqm.items()},
            "probability_of_improvement": [
                {
                    "model": e.model,
                    "baseline": e.baseline,
                    "metric": e.metric,
                    "higher_is_better": e.higher_is_better,
                    "probability": [e.probability.value, e.probability.low, e.probability.high],
                    "runs": list(e.runs),
                    "difference": e.test.difference,
                    "p_better": e.test.p_better,
                    "p_worse": e.test.p_worse,
                    "p_two_sided": e.test.p_two_sided,
                    "exact": e.test.exact,
                    "testable": e.testable,
                    "significant": e.significant,
                }
                for e in self.improvements
            ],
        }

    def __str__(self) -> str:
        lines = [f"IQM over seeds [{100 * self.confidence:g}% stratified bootstrap interval, {self.reps} resamples]"]
        for model, metrics in self.iqm.items():
            runs = len(next(iter(self.per_seed[model].values())))
            lines.append(f"  {model} ({runs} runs): " + ", ".join(f"{name} {estimate}" for name, estimate in metrics.items()))
        lines += [f"  {entry}" for entry in self.improvements]
        return "\n".join(lines)


def cross_seed_statistics(
    per_seed: Mapping[str, Sequence[SafetyMetrics | Mapping[str, Any]] | Mapping[str, Any]],
    metrics: Sequence[str],
    comparisons: Sequence[tuple[str, str]] = (),
    higher_is_better: Mapping[str, bool] | None = None,
    confidence: float = 0.95,
    reps: int = 2000,
    seed: int = 0,
) -> CrossSeedStatistics:
    """Per-seed values, interquartile means with stratified bootstrap intervals, and the probability
    of improvement of one model over another, with rliable.

    :param per_seed: for every model, either one evaluation per seed (:class:`SafetyMetrics`, or its
        ``as_dict()``, as ``results/table1.json`` keeps them under ``"per_seed"``), or a mapping from
        metric name to values of shape (runs,) or (runs, tasks), for instance one column per route count.
    :param metrics: the metrics to aggregate (``"collision_rate"``, ``"success_rate"``, ...).
    :param comparisons: ``(model, baseline)`` pairs: the probability that ``model`` improves on
        ``baseline`` is computed for every metric.
    :param higher_is_better: direction of each metric in a comparison; by default True for
        success rate and score and False for the other built-in metrics (collisions: lower is
        better). Other metric names need an entry here to be compared.
    :param confidence: coverage of the intervals.
    :param reps: bootstrap resamples (rliable's percentile intervals).
    :param seed: seed of the bootstrap. rliable draws its resamples from NumPy's global generator
        whatever ``random_state`` it is given, so the global generator is seeded for the call and
        restored afterwards.
    :raises ValueError: for an unknown model, a missing or non-finite value, or a metric without a direction.
    """
    library, rl_metrics = _rliable()
    confidence = check_real(confidence, "confidence", 0.0, 1.0, low_open=True, high_open=True)
    reps = check_integer(reps, "reps", minimum=1)
    seed = check_integer(seed, "seed", minimum=0)
    if isinstance(metrics, str) or not metrics:
        raise ValueError(f"metrics must be a non-empty list of metric names, got {metrics!r}")
    if not per_seed:
        raise ValueError("per_seed holds no model")
    values = {model: {metric: _values(runs, model, metric) for metric in metrics} for model, runs in per_seed.items()}
    directions = {name: name in HIGHER_IS_BETTER for name in METRIC_NAMES} | dict(higher_is_better or {})
    for pair in comparisons:
        if not (isinstance(pair, tuple) and len(pair) == 2) or any(name not in values for name in pair):
            raise ValueError(f"a comparison must be a (model, baseline) pair of the models {sorted(values)}, got {pair!r}")
    if comparisons:
        undirected = [metric for metric in metrics if metric not in directions]
        if undirected:
            raise ValueError(f"metrics {undirected} need a direction for comparisons: pass higher_is_better={{name: bool}}")

    def iqm(scores: np.ndarray) -> np.ndarray:
        return np.array([rl_metrics.aggregate_iqm(scores)])

    estimates: dict[str, dict[str, Estimate]] = {model: {} for model in values}
    for metric in metrics:
        with _seeded_global_numpy(seed):
            points, intervals = library.get_interval_estimates(
                {model: values[model][metric] for model in values}, iqm, reps=reps, confidence_interval_size=confidence
            )
        for model in values:
            estimates[model][metric] = _estimate(points[model], intervals[model])
    improvements = []
    for model, baseline in comparisons:
        for metric in metrics:
            x, y = values[model][metric], values[baseline][metric]
            if x.shape[1] != y.shape[1]:
                raise ValueError(f"{model} and {baseline} have {x.shape[1]} and {y.shape[1]} tasks for {metric}")
            sign = 1.0 if directions[metric] else -1.0  # lower is better: improvement of -X over -Y
            with _seeded_global_numpy(seed):
                points, intervals = library.get_interval_estimates(
                    {"pair": [sign * x, sign * y]}, rl_metrics.probability_of_improvement, reps=reps,
                    confidence_interval_size=confidence,
                )  # fmt: skip
            probability = _estimate(points["pair"], intervals["pair"])
            runs = (x.shape[0], y.shape[0])
            test = permutation_test(x, y, directions[metric], seed=seed)
            improvements.append(Improvement(model, baseline, metric, directions[metric], probability, runs, test))
    return CrossSeedStatistics(values, estimates, improvements, confidence, reps)


def _values(runs: Any, model: str, metric: str) -> np.ndarray:
    """One model's values of one metric as a finite (runs, tasks) array."""
    if isinstance(runs, Mapping):
        if metric not in runs:
            raise ValueError(f"model {model!r} has no values of {metric!r}; it has {sorted(runs)}")
        raw = runs[metric]
    else:
        raw = []
        for run, evaluation in enumerate(runs):
            value = getattr(evaluation, metric, None) if isinstance(evaluation, SafetyMetrics) else evaluation.get(metric)
            if value is None:
                raise ValueError(f"model {model!r}, run {run}: {metric!r} is not reported")
            raw.append(value)
    try:
        array = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"model {model!r}: the values of {metric!r} must be numbers, got {raw!r}") from None
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2 or array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"model {model!r}: {metric!r} needs values of shape (runs,) or (runs, tasks), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"model {model!r}: {metric!r} has non-finite values {array.ravel().tolist()}")
    return array


def _estimate(point: Any, interval: Any) -> Estimate:
    low, high = np.asarray(interval, dtype=float).ravel()
    return Estimate(float(np.ravel(point)[0]), float(low), float(high))


@contextmanager
def _seeded_global_numpy(seed: int) -> Iterator[None]:
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            # arch warns that its random_state argument is deprecated; rliable passes it on.
            warnings.filterwarnings("ignore", category=FutureWarning, module=r"arch\.")
            yield
    finally:
        np.random.set_state(state)
