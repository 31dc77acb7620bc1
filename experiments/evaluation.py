"""The evaluation and attack jobs: one checkpoint of a finished run on paired scenarios, clean or attacked.

The record is the spec's tags, the run's name, the attack's settings, and the metrics
(``sb3_safedqn.evaluation.SafetyMetrics.as_dict``), in the layout the old script wrote into
``routes.json`` and ``attacks.json``. A finished evaluation is cached under
``cache/evaluations/`` with the digest of the checkpoint it read, and not run again; the cache does
not know the evaluation code, so remove ``cache/`` after changing it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from typing import Any

from experiments.records import ResultsLayout, read_json, write_json
from experiments.specs import AttackSpec, EvalSpec, resolve_algorithm, resolve_vec_env, spec_key, spec_to_dict


def load_checkpoint(results: str, run: str, algorithm: str, checkpoint: str = "selected") -> Any:
    """A run's ``"selected"`` (best validation score) or ``"last"`` checkpoint, on the CPU."""
    path = ResultsLayout(results).checkpoint(run, checkpoint)
    if not os.path.exists(path):
        raise FileNotFoundError(f"run {run!r} has no {checkpoint} checkpoint at {path}: train it first")
    return resolve_algorithm(algorithm).load(path, device="cpu")


def _digest(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _attacked(venv: Any, model: Any, attack: AttackSpec) -> Any:
    from sb3_safedqn.attacks import FGSM, PGD, Always, StrategicallyTimed, Uniform, VecAttack

    if attack.perturbation == "fgsm":
        perturbation: Any = FGSM(attack.epsilon)
    else:
        options = {name: getattr(attack, name) for name in ("steps", "restarts") if getattr(attack, name) is not None}
        perturbation = PGD(attack.epsilon, **options)
    if attack.timing == "always":
        timing: Any = Always()
    elif attack.timing == "uniform":
        timing = Uniform(attack.value)
    else:
        timing = StrategicallyTimed(attack.value)
    label = {} if attack.label is None else {"label": attack.label}
    return VecAttack(venv, model, perturbation, timing=timing, target=attack.target, seed=attack.seed, **label)


def _probe_preferences(spec: EvalSpec, model: Any) -> list[float]:
    """The attack's preference value p(x) at every clean decision of ``probe_steps`` steps of seeded episodes."""
    from sb3_safedqn.attacks import FGSM, Always, VecAttack

    assert spec.attack is not None
    venv = resolve_vec_env(spec.vec_env)(spec.n_envs, **spec.env_kwargs)
    probe = VecAttack(venv, model, FGSM(0.0), timing=Always(), target=spec.attack.target)
    probe.seed(spec.scenarios.base_seed)  # the old script left these episodes unseeded, so its betas were not reproducible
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


def evaluate(spec: EvalSpec, results: str) -> dict[str, Any]:
    """Run the evaluation ``spec`` describes and return its record (cached in the results folder)."""
    from sb3_safedqn.evaluation import evaluate_safety

    layout = ResultsLayout(results)
    checkpoint = layout.checkpoint(spec.run, spec.checkpoint)
    cache = cache_file(spec, results)
    digest = _digest(checkpoint) if os.path.exists(checkpoint) else None
    if digest is not None and os.path.exists(cache):
        cached = read_json(cache)
        if cached["checkpoint_sha256"] == digest:
            return {**spec.tags, **cached["record"], "spec": spec_to_dict(spec)}
    model = load_checkpoint(results, spec.run, spec.algorithm, spec.checkpoint)
    venv = resolve_vec_env(spec.vec_env)(min(spec.n_envs, spec.scenarios.n), **spec.env_kwargs)
    env = venv if spec.attack is None else _attacked(venv, model, spec.attack)
    metrics = evaluate_safety(model, env, scenarios=spec.scenarios.pairs(), certify_epsilon=spec.certify_epsilon)
    record: dict[str, Any] = {"name": spec.run, "checkpoint": spec.checkpoint, "scenarios": spec.scenarios.n}
    if spec.attack is not None:
        record.update({key: getattr(spec.attack, key) for key in ("target", "timing", "epsilon", "value")})
        record.update({"perturbation": spec.attack.perturbation, "steps": spec.attack.steps})
        for name in ("restarts", "label"):
            if getattr(spec.attack, name) is not None:
                record[name] = getattr(spec.attack, name)
    record["metrics"] = metrics.as_dict()
    if spec.keep_episodes:
        record["records"] = dataclasses.asdict(metrics.records)
    if spec.probe_steps:
        record["preferences"] = _probe_preferences(spec, model)
    write_json(cache, {"checkpoint_sha256": digest, "record": record})
    return {**spec.tags, **record, "spec": spec_to_dict(spec)}
