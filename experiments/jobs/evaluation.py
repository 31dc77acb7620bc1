"""The evaluation and attack jobs: one checkpoint of a finished run (or a pilot) on paired scenarios,
clean or attacked.

The record is the spec's tags, the run's name, the attack's settings, and the metrics
(``sb3_safedqn.evaluation.SafetyMetrics.as_dict``), plus what the spec asks to keep: the episodes,
the probe's preference values, the multi-agent scenario summaries. A finished evaluation is cached
under ``cache/evaluations/`` with the digest of the checkpoint it read, and not run again; the
cache does not know the evaluation code, so remove ``cache/`` after changing it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time
from typing import Any, cast

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm

from experiments.jobs.records import CHECKPOINTS, ResultsLayout, read_json, write_json
from experiments.jobs.specs import AttackSpec, EvalSpec, resolve_algorithm, resolve_vec_env, spec_key, spec_to_dict
from sb3_safedqn.attacks import FGSM, PGD, Always, StrategicallyTimed, Uniform, VecAttack
from sb3_safedqn.evaluation import evaluate_safety
from sb3_safedqn.robust import ViolationPGD, WorstCaseSafety


def load_checkpoint(results: str, run: str, algorithm: str, checkpoint: str = "selected") -> Any:
    """A run's ``"selected"`` (best validation score), ``"last"`` or milestone (``"t<transitions>"``) checkpoint,
    on the CPU."""
    path = ResultsLayout(results).checkpoint(run, checkpoint)
    if not os.path.exists(path):
        hint = "train it first" if checkpoint in CHECKPOINTS else "a run keeps the milestones its TrainSpec.milestones name"
        raise FileNotFoundError(f"run {run!r} has no {checkpoint} checkpoint at {path}: {hint}")
    return cast(type[BaseAlgorithm], resolve_algorithm(algorithm)).load(path, device="cpu")


def file_digest(path: str) -> str:
    """The SHA-256 of a file (a checkpoint's, for the caches)."""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _attacked(venv: Any, model: Any, attack: AttackSpec) -> VecAttack:
    options = {name: getattr(attack, name) for name in ("steps", "restarts") if getattr(attack, name) is not None}
    if attack.perturbation == "fgsm":
        perturbation: Any = FGSM(attack.epsilon)
    elif attack.perturbation == "violation-pgd":
        perturbation = ViolationPGD(attack.epsilon, **options)
    else:
        perturbation = PGD(attack.epsilon, **options)
    if attack.timing == "always":
        timing: Any = Always()
    elif attack.timing == "uniform":
        timing = Uniform(cast(float, attack.value))  # None meets Uniform's own check
    else:
        timing = StrategicallyTimed(cast(float, attack.value))  # None meets StrategicallyTimed's own check
    label: dict[str, Any] = {} if attack.label is None else {"label": attack.label}
    if attack.aircraft is not None:
        n_aircraft = venv.n_aircraft
        if attack.aircraft >= n_aircraft:
            raise ValueError(f"AttackSpec.aircraft {attack.aircraft} is not one of the env's {n_aircraft} aircraft")
        label["indices"] = np.arange(venv.num_envs // n_aircraft) * n_aircraft + attack.aircraft
    return VecAttack(venv, model, perturbation, timing=timing, target=attack.target, seed=attack.seed, **label)


def _probe_preferences(spec: EvalSpec, model: Any) -> list[float]:
    """The attack's preference value p(x) at every clean decision of ``probe_steps`` steps of seeded episodes."""
    assert spec.attack is not None
    venv = resolve_vec_env(spec.vec_env)(spec.n_envs, **spec.env_kwargs)
    probe = VecAttack(venv, model, FGSM(0.0), timing=Always(), target=spec.attack.target)
    # Seeded, so that the strategically-timed attacks' beta is reproducible.
    probe.seed(spec.scenarios.base_seed if spec.probe_seed is None else spec.probe_seed)
    obs = probe.reset()
    values: list[float] = []
    for _ in range(spec.probe_steps):
        actions, _ = model.predict(obs, deterministic=True)
        obs, _, _, infos = probe.step(actions)
        values += [float(info["attack"]["preference"]) for info in infos]
    return values


def cache_file(spec: EvalSpec, results: str) -> str:
    """Where the finished evaluation ``spec`` is cached in the results folder."""
    return ResultsLayout(results).evaluation_cache(f"{spec.run}.{spec.checkpoint}.{spec_key(spec)}")


def _player(spec: EvalSpec, results: str) -> Any:
    if spec.pilot is not None:
        return resolve_algorithm(spec.algorithm)(**spec.pilot)
    return load_checkpoint(results, spec.run, spec.algorithm, spec.checkpoint)


def evaluate(spec: EvalSpec, results: str) -> dict[str, Any]:
    """Run the evaluation ``spec`` describes and return its record (cached in the results folder).

    A pilot's evaluation is cached by its spec alone; a run's, also by its checkpoint's digest.
    """
    layout = ResultsLayout(results)
    checkpoint = layout.checkpoint(spec.run, spec.checkpoint)
    cache = cache_file(spec, results)
    digest = file_digest(checkpoint) if spec.pilot is None and os.path.exists(checkpoint) else None
    if (digest is not None or spec.pilot is not None) and os.path.exists(cache):
        cached = read_json(cache)
        if cached["checkpoint_sha256"] == digest:
            return {**spec.tags, **cached["record"], "spec": spec_to_dict(spec)}
    model = _player(spec, results)
    if spec.robust_selection is not None:
        if not hasattr(model, "robust_selection"):
            raise ValueError(
                f"EvalSpec.robust_selection is SafeDQN's worst-case safety rule; run {spec.run!r} is a {type(model).__name__}"
            )
        model.robust_selection = WorstCaseSafety(**spec.robust_selection)
    venv = resolve_vec_env(spec.vec_env)(min(spec.n_envs, spec.scenarios.n), **spec.env_kwargs)
    env = venv if spec.attack is None else _attacked(venv, model, spec.attack)
    certificate = {f"certify_{key}": value for key, value in (spec.certificate or {}).items()}
    wall, cpu = time.perf_counter(), time.process_time()
    metrics = evaluate_safety(
        model, env, scenarios=spec.scenarios.pairs(), certify_epsilon=spec.certify_epsilon, **certificate
    )
    record: dict[str, Any] = {"name": spec.run, "checkpoint": spec.checkpoint, "scenarios": spec.scenarios.n}
    if spec.timed:
        # What playing the scenarios cost this process (the model's decisions, the env and any attack).
        record["seconds"] = {"wall": time.perf_counter() - wall, "cpu": time.process_time() - cpu}
    if spec.robust_selection is not None:
        record["robust_selection"] = dict(spec.robust_selection)
    if spec.certificate is not None:
        record["certificate"] = {**spec.certificate, "epsilon": spec.certify_epsilon}
    if spec.attack is not None:
        record.update({key: getattr(spec.attack, key) for key in ("target", "timing", "epsilon", "value")})
        record.update({"perturbation": spec.attack.perturbation, "steps": spec.attack.steps})
        for name in ("restarts", "label"):
            if getattr(spec.attack, name) is not None:
                record[name] = getattr(spec.attack, name)
        if spec.attack.aircraft is not None:
            record["attacked_aircraft"] = spec.attack.aircraft
    record["metrics"] = metrics.as_dict()
    if spec.keep_episodes:
        record["records"] = dataclasses.asdict(metrics.records)
    if spec.keep_scenarios:
        # The summaries of the scenarios the evaluation queued (an airspace that only filled the rows is untagged).
        played = [s for s in venv.completed_scenarios if any(tag is not None for tag in s.tags)]
        record["scenario_summaries"] = [dataclasses.asdict(s) for s in played]
    if spec.probe_steps:
        record["preferences"] = _probe_preferences(spec, model)
    write_json(cache, {"checkpoint_sha256": digest, "record": record})
    return {**spec.tags, **record, "spec": spec_to_dict(spec)}
