"""The training job: train one :class:`~experiments.jobs.specs.TrainSpec`, resumably.

Every ``eval_every`` transitions three callbacks run on the same step, once SB3 has finished that
step (stored its transitions, updated the target network and trained; see ``_AtStepEnd``), in this order:

1. :class:`sb3_safedqn.evaluation.SafetyEvalCallback` evaluates on the validation scenarios (the
   training curve) and keeps the best-scoring model as ``best_model.zip``;
2. SB3's ``CheckpointCallback`` saves the model and its replay buffer;
3. ``_Commit`` writes ``state.json`` (the curve, the time and episodes so far, and which checkpoint
   they belong to) atomically, and removes the older replay buffers.

``state.json`` is the commit point: a resumed run loads the checkpoint it names, with its curve and
best-so-far, and continues with ``reset_num_timesteps=False``, so its exploration, learning-rate,
target-update, evaluation and checkpoint schedules are those of an uninterrupted run. A finished
run writes ``runs/<run>.json`` and is skipped from then on.
"""

from __future__ import annotations

import glob
import math
import os
import re
import shutil
import time
from typing import Any, cast

from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecMonitor

from experiments.jobs.defences import build_robust
from experiments.jobs.records import ResultsLayout, milestone_checkpoint, read_json, write_json
from experiments.jobs.schedules import build_learning_rate
from experiments.jobs.specs import (
    TrainSpec,
    resolve_algorithm,
    resolve_policy,
    resolve_policy_kwargs,
    resolve_vec_env,
    spec_to_dict,
    warm_start_learning_starts,
)
from sb3_safedqn.common.curriculum import EnvCurriculum
from sb3_safedqn.common.resume import continuation_seed
from sb3_safedqn.evaluation import SafetyEvalCallback

STATE = "state.json"


class _AtStepEnd(CallbackList):
    """Runs its callbacks' ``on_step`` once SB3 has finished the step, at the next rollout's start or at
    the end of training, with the step's locals.

    SB3 calls ``on_step`` in the middle of a step: before it stores the step's transitions, counts its
    episodes, updates the target network (DQN's ``_on_step``) and trains. A checkpoint taken there lacks
    all of these, and a run resumed from it is one step behind an uninterrupted run. Here the model that
    is evaluated, checkpointed and resumed is the model after the step. (With ``train_freq`` of n steps
    the callbacks run at the end of each rollout of n steps; a False return stops training a step later.)
    """

    def __init__(self, callbacks: list[BaseCallback]) -> None:
        super().__init__(callbacks)
        self._pending = 0
        self._stop = False

    def _on_step(self) -> bool:
        self._pending += 1
        return not self._stop

    def _flush(self) -> None:
        for _ in range(self._pending):
            for callback in self.callbacks:
                if not callback.on_step():
                    self._stop = True
        self._pending = 0

    def _on_rollout_start(self) -> None:
        self._flush()
        super()._on_rollout_start()

    def _on_training_end(self) -> None:
        self._flush()
        super()._on_training_end()


class _Commit(BaseCallback):
    """Writes the run's state next to each checkpoint; the last of the three callbacks of a step."""

    def __init__(self, spec: TrainSpec, work: str, evaluation: Any, state: dict[str, Any]) -> None:
        super().__init__()
        self.spec, self.work, self.evaluation, self.state = spec, work, evaluation, state
        self.save_freq = spec.eval_every // spec.n_envs
        self.started = time.time()

    def _on_step(self) -> bool:
        self.state["episodes"] += int(sum(self.locals["dones"]))
        if self.n_calls % self.save_freq:
            return True
        now = time.time()
        self.state["seconds"] += now - self.started
        self.started = now
        self.state["timesteps"] = self.num_timesteps
        self.state["curve"] = list(self.evaluation.history)
        write_json(os.path.join(self.work, STATE), self.state)
        for path in _files(self.work, self.spec.name, "replay_buffer_", "pkl"):
            if _steps(path) < self.num_timesteps:
                os.remove(path)
        point = self.state["curve"][-1]
        print(
            f"[{self.spec.name}] {self.num_timesteps:,}/{self.spec.timesteps:,}: validation success "
            f"{point['success_rate']:.3f}, collision {point['collision_rate']:.3f}, score {point['mean_score']:.3f}",
            flush=True,
        )
        return True


def _files(work: str, name: str, kind: str, extension: str) -> list[str]:
    """CheckpointCallback's files of one kind (``""`` for models, ``"replay_buffer_"``)."""
    return glob.glob(os.path.join(glob.escape(work), f"{glob.escape(name)}_{kind}*_steps.{extension}"))


def _steps(path: str) -> int:
    match = re.search(r"_(\d+)_steps\.\w+$", path)
    assert match is not None, path
    return int(match.group(1))


def _checkpoint(work: str, name: str, timesteps: int, kind: str = "", extension: str = "zip") -> str:
    return os.path.join(work, f"{name}_{kind}{timesteps}_steps.{extension}")


def selected_point(curve: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The curve point SafetyEvalCallback keeps as its best model: the first with the highest score."""
    best = None
    for point in curve:
        if not math.isnan(point["mean_score"]) and (best is None or point["mean_score"] > best["mean_score"]):
            best = point
    return None if best is None else {"timesteps": best["timesteps"], "mean_score": best["mean_score"]}


def _same_training(record: dict[str, Any], spec: TrainSpec) -> bool:
    """Whether a finished record was trained by this spec (tags aside). The first records carry no spec
    (:func:`~experiments.jobs.records.record_algorithm` names them); they are matched on what they do
    record: timesteps, seed and the env settings."""
    if "spec" not in record:
        return record["timesteps"] == spec.timesteps and record["seed"] == spec.seed and record["env"] == spec.env_kwargs
    theirs, ours = dict(record["spec"]), spec_to_dict(spec)
    theirs.pop("tags", None)
    ours.pop("tags", None)
    return theirs == ours


def _build_model(spec: TrainSpec, env: Any) -> Any:
    kwargs = dict(spec.hyperparameters)
    if "learning_rate" in kwargs:
        kwargs["learning_rate"] = build_learning_rate(kwargs["learning_rate"], spec.timesteps)
    if "robust" in kwargs:
        kwargs["robust"] = build_robust(kwargs["robust"])
    if "policy_kwargs" in kwargs:
        kwargs["policy_kwargs"] = resolve_policy_kwargs(kwargs["policy_kwargs"])
    return resolve_algorithm(spec.algorithm)(resolve_policy(spec.policy), env, seed=spec.seed, device="cpu", **kwargs)


def _warm_started_model(spec: TrainSpec, env: Any, layout: ResultsLayout) -> Any:
    """The natural run's checkpoint, set up for robust fine-tuning (``setup_fine_tuning``) with its
    timestep count restarted, so that the run's schedules, evaluations and checkpoints count the
    fine-tuning budget from 0 and a resumed run continues them as any other run does."""
    warm = dict(spec.warm_start or {})
    source = layout.checkpoint(warm.pop("run"), warm.pop("checkpoint", "selected"))
    if not os.path.exists(source):
        raise FileNotFoundError(
            f"{spec.name} fine-tunes {source}, which does not exist: train the natural run "
            f"{spec.warm_start and spec.warm_start['run']!r} first (or fetch its checkpoint)"
        )
    cls = cast(type[OffPolicyAlgorithm], resolve_algorithm(spec.algorithm))
    if not hasattr(cls, "setup_fine_tuning"):
        raise ValueError(
            f"{spec.name}: a warm start needs an algorithm with setup_fine_tuning (SafeDQN, RobustDQN), got {spec.algorithm}"
        )
    model: Any = cls.load(source, env=env, device="cpu")
    model.set_random_seed(spec.seed)
    learning_rate = spec.hyperparameters.get("learning_rate")
    model.setup_fine_tuning(
        spec.timesteps,
        build_robust(spec.hyperparameters.get("robust")),
        learning_starts=warm.pop("learning_starts", warm_start_learning_starts(spec.timesteps)),
        learning_rate=None if learning_rate is None else build_learning_rate(learning_rate, spec.timesteps),
        **warm,
    )
    model.num_timesteps, model._episode_num = 0, 0
    return model


def _curriculum(spec: TrainSpec, vec_env: Any) -> EnvCurriculum | None:
    """The spec's curriculum as an :class:`EnvCurriculum` whose stages build ``vec_env`` with each stage's settings."""
    if spec.curriculum is None:
        return None

    def stage(settings: dict[str, Any]) -> Any:
        return lambda: VecMonitor(vec_env(spec.n_envs, **{**spec.env_kwargs, **settings}))

    # Every stage's env is built once here, so that a stage that cannot take the model's place fails at
    # the start of the job, not when training reaches it.
    target = vec_env(spec.n_envs, **spec.env_kwargs)
    for start, settings in spec.curriculum:
        try:
            env = vec_env(spec.n_envs, **{**spec.env_kwargs, **settings})
        except (TypeError, ValueError) as error:
            raise ValueError(
                f"{spec.name}: the curriculum's stage from {start:,} transitions ({settings}): {error}"
            ) from error
        same = (env.num_envs, env.observation_space, env.action_space) == (
            target.num_envs, target.observation_space, target.action_space
        )  # fmt: skip
        env.close()
        if not same:
            raise ValueError(
                f"{spec.name}: the curriculum's stage from {start:,} transitions ({settings}) gives an env of "
                f"{env.num_envs} rows and observation space {env.observation_space}; every stage needs the spec's "
                f"{target.num_envs} rows and {target.observation_space} (the replay buffer and the network are the run's)"
            )
    target.close()
    return EnvCurriculum([(start, stage(settings)) for start, settings in spec.curriculum], verbose=1)


def train(spec: TrainSpec, results: str, callback: BaseCallback | None = None) -> dict[str, Any]:
    """Train ``spec`` into the results folder and return its run record (also ``runs/<run>.json``).

    A finished run is returned as it is; an interrupted one continues from its last checkpoint.

    :param spec: the job.
    :param results: the results folder.
    :param callback: an extra SB3 callback, called on every step as SB3 calls callbacks (in the middle of the step).
    :raises ValueError: when a finished record of this name was trained by another spec.
    :raises RuntimeError: when a callback stopped training before the spec's timesteps.
    """
    layout = ResultsLayout(results)
    work = layout.work_dir(spec.name)
    record_path = layout.run_record(spec.name)
    if os.path.exists(record_path):
        record = read_json(record_path)
        if not _same_training(record, spec):
            raise ValueError(
                f"{record_path} was trained with other settings than this spec; use another --results folder or remove it"
            )
        shutil.rmtree(work, ignore_errors=True)  # left over if the last run stopped right after finishing
        return record
    state_path = os.path.join(work, STATE)

    vec_env = resolve_vec_env(spec.vec_env)
    curriculum = _curriculum(spec, vec_env)
    resumed_at = read_json(state_path)["timesteps"] if os.path.exists(state_path) else 0
    train_env = VecMonitor(vec_env(spec.n_envs, **spec.env_kwargs)) if curriculum is None else curriculum.env_at(resumed_at)
    # No more envs than scenarios: each scenario's outcome depends on its seed alone, not on the batch.
    validation_env = vec_env(min(spec.validation_n_envs, spec.validation.n), **spec.validation_env_kwargs)
    if os.path.exists(state_path):
        state = read_json(state_path)
        cls = cast(type[OffPolicyAlgorithm], resolve_algorithm(spec.algorithm))  # it has a replay buffer to resume
        model = cls.load(_checkpoint(work, spec.name, state["timesteps"]), env=train_env, device="cpu")
        model.load_replay_buffer(_checkpoint(work, spec.name, state["timesteps"], "replay_buffer_", "pkl"))
        # A fresh training env replaces the interrupted one; seeding it from the resume point keeps a
        # resumed run a function of its spec and where it stopped (and off the evaluation scenarios' seeds).
        model.set_random_seed(continuation_seed(spec.seed, model.num_timesteps))
        # The evaluation may have replaced best_model.zip after the committed checkpoint was written:
        # restore the best of the committed curve from its checkpoint.
        best = selected_point(state["curve"])
        if best is not None:
            shutil.copyfile(_checkpoint(work, spec.name, best["timesteps"]), os.path.join(work, "best_model.zip"))
        print(f"[{spec.name}] resuming at {model.num_timesteps:,} of {spec.timesteps:,} transitions", flush=True)
    else:
        shutil.rmtree(work, ignore_errors=True)  # nothing committed yet: start clean
        state = {"timesteps": 0, "curve": [], "seconds": 0.0, "episodes": 0}
        model = _build_model(spec, train_env) if spec.warm_start is None else _warm_started_model(spec, train_env, layout)

    frequency = spec.eval_every // spec.n_envs
    evaluation = SafetyEvalCallback(
        validation_env,
        scenarios=spec.validation.pairs(),
        eval_freq=frequency,
        best_metric="mean_score",
        best_model_save_path=work,
        verbose=0,
    )
    evaluation.history = list(state["curve"])
    best = selected_point(state["curve"])
    evaluation.best_value = None if best is None else best["mean_score"]
    checkpoints = CheckpointCallback(frequency, work, name_prefix=spec.name, save_replay_buffer=True)
    commit = _Commit(spec, work, evaluation, state)
    callbacks = [evaluation, checkpoints, commit]
    for item in callbacks:
        # Count calls from the start of training, so that the schedules do not restart on resume.
        item.n_calls = model.num_timesteps // spec.n_envs
    extra = [c for c in (curriculum, callback) if c is not None]
    callbacks_of_learn = CallbackList([_AtStepEnd(callbacks), *extra])
    model.learn(spec.timesteps - model.num_timesteps, callback=callbacks_of_learn, reset_num_timesteps=False)
    if model.num_timesteps < spec.timesteps:
        raise RuntimeError(
            f"training of {spec.name} stopped at {model.num_timesteps:,} of {spec.timesteps:,} transitions "
            "(a callback returned False); run it again to continue from its last checkpoint"
        )

    shutil.copyfile(os.path.join(work, "best_model.zip"), layout.checkpoint(spec.name, "selected"))
    model.save(layout.checkpoint(spec.name, "last"))
    for timesteps in spec.milestones:
        shutil.copyfile(_checkpoint(work, spec.name, timesteps), layout.checkpoint(spec.name, milestone_checkpoint(timesteps)))
    record = {
        **spec.tags,
        "name": spec.name,
        "algorithm": spec.algorithm,
        "seed": spec.seed,
        "timesteps": model.num_timesteps,
        "training_episodes": state["episodes"],
        "seconds": state["seconds"],
        "curve": state["curve"],
        "selected": selected_point(state["curve"]),
        "env": spec.env_kwargs,
        "hyperparameters": spec.hyperparameters,
        "spec": spec_to_dict(spec),
    }
    write_json(record_path, record)
    shutil.rmtree(work)
    return record
