"""Search SafeDQN-X's training recipe for the shortest time to quality: an Optuna study, resumable and shared.

A trial trains SafeDQN-X as time_to_quality.py does (its ``build``: the experiments' settings with the
trial's changes) for at most ``--budget`` transitions, in one ``learn(--budget)`` so that the exploration
schedule runs over the budget. Every ``--every`` transitions it is evaluated on time_to_quality's
validation scenarios (the first ``--validation-scenarios`` of the 200), and it stops at the first point
that meets the quality there (at most 1.5% collisions, at least 98% success).

The objective, minimised, is the trial's CPU time (``time.process_time``: building, training and the
evaluations) until that point. A trial that does not reach it within the budget scores its whole CPU time
times ``1 + shortfall / SHORTFALL_UNIT``, the shortfall being how far its last evaluation is from the
quality (collision points above 1.5% plus success points below 98%), so that a near miss ranks above a
far one and a budget-exceeded trial above none that reached it sooner. Every evaluation reports this
score so far to Optuna, and the median pruner stops a trial whose score is worse than the median of the
completed trials at the same point (from the second evaluation, after the first five trials).

The knobs (``--knobs``, default all; the others keep the experiments' values): n_steps, learning_rate,
batch_size, transitions_per_gradient_step (made into ``train_freq`` and ``gradient_steps`` for the
trial's envs), n_envs (the training VecEnv's size), target_update_interval, exploration_fraction,
exploration_final_eps and learning_starts. A new study first measures the experiments' settings.

The held-out scenarios are not used: the search chooses on the validation scenarios, and the winner is
measured on the held-out ones by time_to_quality.py, whose command this prints with the winner's
``--set`` line. ``--storage`` (an Optuna RDB URL) keeps the study: run the same command again, or in
several processes at once (each with its own ``--seed``, the sampler's), to add trials to it; create it
first with ``--n-trials 0``, so that only one process starts it (``--n-trials 0`` also reports it). Trial
``n`` trains with model seed ``n``; with the same ``--seed`` and trial order, the first ten trials
(TPE's random start) are the same, and later ones depend on the measured times.

    python benchmarks/tune_recipe.py --storage sqlite:///tune.db --study-name freeflight-fast --n-trials 20 \\
        [--budget 400000] [--every 40000] [--seed 0] [--knobs n_steps learning_rate ...]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from typing import Any

import optuna
import torch as th
from _timing import machine
from stable_baselines3.common.callbacks import BaseCallback
from time_to_quality import MAX_COLLISIONS, MIN_SUCCESS, VALIDATION, build, evaluation_env, meets, scenario_set

# time_to_quality has put the repository root, where experiments/ is, on the path.
from experiments.jobs.settings import ENV_ID, load_settings, recipe_key
from sb3_safedqn.evaluation import evaluate_safety

MODEL = "SafeDQN-X"
#: A rate point (1%) short of the quality costs an unmet trial its CPU time once more.
SHORTFALL_UNIT = 0.01
#: The median pruner's start: trials completed before it prunes, and evaluations before it does (see main).
PRUNER_STARTUP_TRIALS = 5
PRUNER_WARMUP_EVALUATIONS = 2
#: A stored study's trials beat every HEARTBEAT_S; one silent for HEARTBEAT_GRACE_S (its process was
#: killed) is failed when the study is next opened, and run again once with the same knobs.
HEARTBEAT_S = 60
HEARTBEAT_GRACE_S = 180

#: The search space. Powers of two for the envs and the transitions per gradient step, so that one divides
#: the other and ``train_freq`` and ``gradient_steps`` are whole numbers.
N_STEPS = (1, 5)
LEARNING_RATE = (1e-4, 3e-3)
BATCH_SIZES = (32, 64, 128, 256)
TRANSITIONS_PER_GRADIENT_STEP = (2, 4, 8, 16, 32)
N_ENVS = (4, 8, 16, 32)
TARGET_UPDATE_INTERVALS = (1000, 2000, 4000, 8000, 16000)
EXPLORATION_FRACTION = (0.05, 0.5)
EXPLORATION_FINAL_EPS = (0.005, 0.1)
LEARNING_STARTS = (1000, 5000, 10000)
KNOBS = (
    "n_steps",
    "learning_rate",
    "batch_size",
    "transitions_per_gradient_step",
    "n_envs",
    "target_update_interval",
    "exploration_fraction",
    "exploration_final_eps",
    "learning_starts",
)


def baseline() -> dict[str, Any]:
    """The knobs' values in the experiments' settings (hyperparams/safedqn.yml)."""
    settings = load_settings("safedqn")
    kwargs = settings.model_kwargs()
    values = {knob: kwargs[knob] for knob in KNOBS if knob in kwargs}
    values["n_steps"] = kwargs.get("n_steps", 1)
    values["n_envs"] = settings.n_envs
    values["transitions_per_gradient_step"] = settings.n_envs * kwargs["train_freq"] // kwargs["gradient_steps"]
    return values


def suggest(trial: optuna.Trial, knobs: Sequence[str]) -> dict[str, Any]:
    """Every knob's value for ``trial``: drawn for ``knobs``, the experiments' value for the others.

    :param trial: the Optuna trial.
    :param knobs: the knobs searched, names of :data:`KNOBS`.
    """
    draws = {
        "n_steps": lambda: trial.suggest_int("n_steps", *N_STEPS),
        "learning_rate": lambda: trial.suggest_float("learning_rate", *LEARNING_RATE, log=True),
        "batch_size": lambda: trial.suggest_categorical("batch_size", BATCH_SIZES),
        "transitions_per_gradient_step": lambda: trial.suggest_categorical(
            "transitions_per_gradient_step", TRANSITIONS_PER_GRADIENT_STEP
        ),
        "n_envs": lambda: trial.suggest_categorical("n_envs", N_ENVS),
        "target_update_interval": lambda: trial.suggest_categorical("target_update_interval", TARGET_UPDATE_INTERVALS),
        "exploration_fraction": lambda: trial.suggest_float("exploration_fraction", *EXPLORATION_FRACTION),
        "exploration_final_eps": lambda: trial.suggest_float("exploration_final_eps", *EXPLORATION_FINAL_EPS, log=True),
        "learning_starts": lambda: trial.suggest_categorical("learning_starts", LEARNING_STARTS),
    }
    return {**baseline(), **{knob: draws[knob]() for knob in KNOBS if knob in knobs}}


def recipe_changes(values: dict[str, Any]) -> dict[str, Any]:
    """The knobs' ``values`` as time_to_quality's changes: constructor arguments and ``n_envs``, with the
    transitions per gradient step made into ``train_freq`` (env steps between updates) and ``gradient_steps``.

    :param values: every knob of :data:`KNOBS`.
    :raises ValueError: where neither the envs nor the transitions per gradient step divides the other.
    """
    changes = {knob: value for knob, value in values.items() if knob != "transitions_per_gradient_step"}
    per_step, envs = values["transitions_per_gradient_step"], values["n_envs"]
    if per_step % envs and envs % per_step:
        raise ValueError(f"transitions_per_gradient_step {per_step} and n_envs {envs}: one must divide the other")
    changes["train_freq"], changes["gradient_steps"] = max(per_step // envs, 1), max(envs // per_step, 1)
    return changes


def set_line(changes: dict[str, Any]) -> str:
    """``changes`` as time_to_quality.py's ``--set`` arguments (each value JSON, as _timing.parse_changes reads it).

    :param changes: a recipe's changes.
    """
    return "--set " + " ".join(f"{key}={json.dumps(value)}" for key, value in changes.items())


def shortfall(metrics: Any) -> float:
    """How far ``metrics`` are from the quality: collision rate above it plus success rate below it (0 where met).

    :param metrics: a :class:`~sb3_safedqn.evaluation.SafetyMetrics`.
    """
    return max(0.0, metrics.collision_rate - MAX_COLLISIONS) + max(0.0, MIN_SUCCESS - metrics.success_rate)


def score(cpu_s: float, metrics: Any) -> float:
    """The objective of a trial that stops with ``metrics`` after ``cpu_s`` CPU seconds (its CPU time where met).

    :param cpu_s: the trial's CPU seconds so far.
    :param metrics: its latest validation metrics.
    """
    return cpu_s * (1.0 + shortfall(metrics) / SHORTFALL_UNIT)


class ValidationCheck(BaseCallback):
    """Every ``every`` transitions: evaluate on the validation scenarios, report the score so far to the trial,
    and stop training where the quality is met or the pruner says so."""

    def __init__(self, trial: optuna.Trial, every: int, n_scenarios: int, start_cpu: float) -> None:
        super().__init__()
        self.trial, self.every, self.start_cpu = trial, every, start_cpu
        self.env, self.scenarios = evaluation_env(), scenario_set(VALIDATION, n_scenarios)
        self.metrics: Any = None
        self.reached: int | None = None
        self.pruned = False

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every:
            return True
        self.metrics = evaluate_safety(self.model, self.env, scenarios=self.scenarios)
        self.trial.report(score(time.process_time() - self.start_cpu, self.metrics), self.num_timesteps)
        if meets(self.metrics):
            self.reached = self.num_timesteps
            return False
        self.pruned = self.trial.should_prune()
        return not self.pruned


def objective(trial: optuna.Trial, knobs: Sequence[str], budget: int, every: int, n_scenarios: int) -> float:
    """Train one trial's recipe; its score (see the module docstring). The trial's user attributes keep its
    changes, model seed, where it reached the quality, its transitions, CPU seconds and last validation.

    :param trial: the Optuna trial.
    :param knobs: the knobs searched.
    :param budget: its transitions at most.
    :param every: transitions between evaluations.
    :param n_scenarios: the validation scenarios evaluated (the first of :data:`VALIDATION`).
    :raises optuna.TrialPruned: where the pruner stopped it.
    """
    start = time.process_time()
    changes = recipe_changes(suggest(trial, knobs))
    model = build(MODEL, trial.number, changes)
    check = ValidationCheck(trial, every, n_scenarios, start)
    model.learn(budget, callback=check)
    cpu_s = time.process_time() - start
    for key, value in {
        "changes": changes,
        "model_seed": trial.number,
        "reached": check.reached,
        "transitions": model.num_timesteps,
        "cpu_s": cpu_s,
        "validation": check.metrics.as_dict(),
    }.items():
        trial.set_user_attr(key, value)
    print(
        f"  trial {trial.number}: {'reached at ' + format(check.reached, ',') if check.reached else 'not reached'}"
        f" after {model.num_timesteps:,} transitions, {cpu_s:.1f} CPU s; {set_line(changes)}",
        flush=True,
    )
    if check.pruned:
        raise optuna.TrialPruned(f"pruned at {model.num_timesteps:,} transitions")
    return score(cpu_s, check.metrics)


def open_study(
    storage: str | None, study_name: str | None, seed: int, every: int, protocol: dict[str, Any], load_if_exists: bool
) -> optuna.Study:
    """The study, new or (``load_if_exists``) resumed; a new one starts with the experiments' settings.

    :param storage: an Optuna storage URL (None: in memory).
    :param study_name: its name in the storage.
    :param seed: the TPE sampler's seed.
    :param every: transitions between evaluations (the pruner's steps).
    :param protocol: what makes trials comparable (budget, evaluation); a resumed study must have the same.
    :param load_if_exists: resume a study of that name.
    :raises ValueError: for a resumed study run with another protocol.
    """
    rdb = None
    if storage is not None:
        rdb = optuna.storages.RDBStorage(
            storage,
            heartbeat_interval=HEARTBEAT_S,
            grace_period=HEARTBEAT_GRACE_S,
            heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=1),
        )
    study = optuna.create_study(
        storage=rdb,
        study_name=study_name,
        direction="minimize",
        sampler=optuna.samplers.TPESampler(seed=seed),
        pruner=optuna.pruners.MedianPruner(PRUNER_STARTUP_TRIALS, n_warmup_steps=PRUNER_WARMUP_EVALUATIONS * every),
        load_if_exists=load_if_exists,
    )
    saved = study.user_attrs.get("protocol")
    if saved is None:
        study.set_user_attr("protocol", protocol)
        if not study.trials:
            study.enqueue_trial({knob: value for knob, value in baseline().items() if knob in protocol["knobs"]})
    elif saved != protocol:
        raise ValueError(f"study {study_name!r} was run with {saved}, not {protocol}: its trials would not compare")
    if rdb is not None:
        # A trial whose process died stays RUNNING without this, in every report and forever.
        optuna.storages.fail_stale_trials(study)
    return study


def report(study: optuna.Study, budget: int, every: int) -> None:
    """Print the trials, the best one's ``--set`` line, the command that measures it, and its YAML entry.

    :param study: the study.
    :param budget: its trials' budget (the measuring command's ``--max-timesteps`` and the entry's ``n_timesteps``).
    :param every: transitions between its evaluations.
    """
    print("\ntrial | state | score (CPU s) | reached at | CPU s")
    for t in study.trials:
        value = "-" if t.value is None else f"{t.value:.1f}"
        reached, cpu = t.user_attrs.get("reached"), t.user_attrs.get("cpu_s")
        reached_text, cpu_text = "-" if reached is None else f"{reached:,}", "-" if cpu is None else f"{cpu:.1f}"
        print(f"{t.number} | {t.state.name} | {value} | {reached_text} | {cpu_text}")
    completed = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    if not completed:
        print("no trial has completed yet")
        return
    best = study.best_trial
    changes = best.user_attrs["changes"]
    verdict = "reached the quality" if best.user_attrs["reached"] else "did not reach the quality"
    print(f"\nbest: trial {best.number}, score {best.value:.1f} CPU s ({verdict} on the validation scenarios)")
    print(set_line(changes))
    print("measure it on the held-out scenarios:")
    print(
        f"  python benchmarks/time_to_quality.py --models {MODEL} --seeds 0 1 2 --every {every} "
        f"--max-timesteps {budget} {set_line(changes)}"
    )
    print("as a recipe of hyperparams/safedqn.yml (the demo's --recipe NAME), once measured:")
    print(f"  {recipe_key(ENV_ID, 'NAME')}:")
    print("    <<: *freeflight")
    for key, value in {"n_timesteps": budget, **changes}.items():
        print(f"    {key}: {json.dumps(value)}")


def main(argv: Sequence[str] | None = None) -> None:
    """Run the search (the module docstring); ``argv`` defaults to the command line.

    :param argv: the arguments.
    """
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--budget", type=int, default=400_000, help="a trial's transitions at most (a multiple of --every)")
    parser.add_argument("--every", type=int, default=40_000, help="transitions between evaluations (a multiple of n_envs)")
    parser.add_argument(
        "--validation-scenarios", type=int, default=VALIDATION[0], help=f"the first N of the {VALIDATION[0]} scenarios"
    )
    parser.add_argument("--knobs", nargs="+", choices=KNOBS, default=list(KNOBS), help="the knobs searched")
    parser.add_argument("--n-trials", type=int, default=10, help="trials this process runs (0: create or report the study)")
    parser.add_argument("--seed", type=int, default=0, help="the sampler's seed (one per process sharing a study)")
    parser.add_argument("--storage", default=None, help="an Optuna storage URL, e.g. sqlite:///tune.db (default: memory)")
    parser.add_argument("--study-name", default=None, help="the study's name in the storage")
    parser.add_argument("--load-if-exists", action="store_true", help="resume the study of that name")
    args = parser.parse_args(argv)
    envs = N_ENVS if "n_envs" in args.knobs else (baseline()["n_envs"],)
    if args.every <= 0 or args.every % math.lcm(*envs):
        parser.error(f"--every must be a positive multiple of every n_envs searched {envs}, got {args.every}")
    if args.budget <= 0 or args.budget % args.every:
        parser.error(f"--budget must be a positive multiple of --every ({args.every}), got {args.budget}")
    if args.validation_scenarios < 1:
        parser.error(f"--validation-scenarios must be at least 1, got {args.validation_scenarios}")
    if args.n_trials < 0:
        parser.error(f"--n-trials must be at least 0, got {args.n_trials}")
    if args.load_if_exists and args.storage is None:
        parser.error("--load-if-exists needs --storage: an in-memory study cannot be resumed")
    th.set_num_threads(1)
    protocol = {"budget": args.budget, "every": args.every, "validation_scenarios": args.validation_scenarios}
    protocol["knobs"] = sorted(args.knobs)
    study = open_study(args.storage, args.study_name, args.seed, args.every, protocol, args.load_if_exists)
    finished = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED))
    print(f"recipe search ({machine()}): {len(finished)} trials finished so far; {protocol}", flush=True)
    study.optimize(
        lambda trial: objective(trial, args.knobs, args.budget, args.every, args.validation_scenarios), n_trials=args.n_trials
    )
    report(study, args.budget, args.every)


if __name__ == "__main__":
    main()
