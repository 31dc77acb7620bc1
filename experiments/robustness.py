"""Robust SafeDQN-X against observation attacks: adversarial training beside vanilla SafeDQN-X and DQN-X (issue 10).

SafeDQN-X-adv trains SafeDQN-X (hyperparams/safedqn.yml, random 3-25 routes, the k = 3 nearest,
the mean rule) with :class:`sb3_safedqn.robust.AdversarialTraining` as :data:`ROBUST` describes it:
half of each replay batch replaced by PGD-5 at epsilon 0.03 aimed at the total Q, the configuration
that kept SafeDQN-X working in docs/robustness.md's sanity runs (SA-DQN's regulariser at its
defaults collapsed to one action there). The vanilla SafeDQN-X and DQN-X runs are the paper study's
(the same names and specs), so those in ``--results`` are reused.

Every model (selected checkpoint, and the last one where every seed has it) meets the same 1000
ten-route scenarios:

* clean, with the fraction of decisions certified at epsilon 0.03 (IBP, ``certify``);
* FGSM and PGD (20 steps, a random start; the library's PGD has no restarts) on every decision at
  epsilon 0.01, 0.03, 0.05 and 0.1, aimed at every target the model has (goal, safety and total Q
  for SafeDQN, total for DQN); per model and epsilon, the target with the most collisions is kept
  (:func:`experiments.comparison.evaluate_and_compare`);
* strategically-timed PGD-20 attacks at epsilon 0.03 on the safety head (DQN: total Q) at about 5%
  and 25% of decisions, beta set per run from its clean preferences (as :mod:`experiments.attack_plan`).

    python -m experiments.robustness [--seeds 0 1] [--budget default|smoke] [--timesteps N]
                                     [--results results] [--processes 2] [--stages train,evaluate]
                                     [--epsilons 0.01 0.03 0.05 0.1] [--checkpoints selected last]

Outputs in ``--results``: robustness.json, robustness.md and figures/robustness_epsilon.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from experiments import comparison
from experiments.attack_plan import PROBE_STEPS
from experiments.paper import MODELS, Budget, budgets, run_name, training_specs
from experiments.records import ResultsLayout, write_json
from experiments.runner import BACKENDS, Backend, make_backend
from experiments.specs import AttackSpec, EvalSpec, ScenarioSet, TrainSpec, evaluation_of

#: The defence (experiments.defences' JSON form).
ROBUST = {"defence": "adversarial", "epsilon": 0.03, "perturbation": "pgd", "steps": 5, "probability": 0.5, "target": "total"}
ROBUST_MODEL = "SafeDQN-X-adv"
BASELINES = ("DQN-X", "SafeDQN-X")
SCENARIOS = ScenarioSet(1000, 10, 200_000)
#: The strategically-timed attacks' beta is calibrated on other scenarios than the test ones.
PROBE_SCENARIOS = ScenarioSet(100, 10, 400_000)
EPSILONS = (0.01, 0.03, 0.05, 0.1)
#: PGD's steps, in the every-decision and the strategically-timed attacks.
PGD_STEPS = 20
ST_EPSILON = 0.03
ST_FREQUENCIES = (0.05, 0.25)
CERTIFY_EPSILON = 0.03
#: Envs of each evaluation: 500 play 1000 scenarios about 1.8 times as fast as EvalSpec's 100 under PGD-20
#: (measured on SafeDQN-X), the attack's gradients batched over more decisions.
EVAL_N_ENVS = 500
CHECKPOINTS = ("selected", "last")


def robust_model_name(timesteps: int, default_timesteps: int) -> str:
    """``SafeDQN-X-adv`` at the default budget, ``SafeDQN-X-adv<k>k`` at another (distinct run names)."""
    if timesteps == default_timesteps:
        return ROBUST_MODEL
    return f"{ROBUST_MODEL}{timesteps // 1000}k" if timesteps % 1000 == 0 else f"{ROBUST_MODEL}{timesteps}"


def study_specs(seeds: Sequence[int], budget: str | Budget = "default", timesteps: int | None = None) -> list[TrainSpec]:
    """The vanilla DQN-X and SafeDQN-X runs of the paper study at ``budget`` (a name of
    :func:`experiments.paper.budgets` or a :class:`~experiments.paper.Budget`), and SafeDQN-X-adv at
    ``timesteps`` (default: the budget's), on every seed."""
    base = dataclasses.replace(budgets()[budget] if isinstance(budget, str) else budget, seeds=tuple(seeds))
    timesteps = base.timesteps if timesteps is None else timesteps
    if timesteps % base.eval_every:
        raise ValueError(f"--timesteps {timesteps} must be a multiple of the budget's evaluation interval {base.eval_every}")
    vanilla = training_specs(base, models=BASELINES, k_curves=False)
    model = robust_model_name(timesteps, base.timesteps)
    robust = [
        dataclasses.replace(
            spec, name=run_name(model, spec.seed), timesteps=timesteps,
            hyperparameters={**spec.hyperparameters, "robust": ROBUST}, tags={**spec.tags, "model": model},
        )  # fmt: skip
        for spec in training_specs(dataclasses.replace(base, timesteps=timesteps), models=("SafeDQN-X",), k_curves=False)
    ]
    return vanilla + robust


def _targets_of(model: str) -> tuple[str, ...]:
    return ("total",) if MODELS.get(model, MODELS["SafeDQN-X"]).algorithm == "DQN" else ("goal", "safety", "total")


def _st_target(model: str) -> str:
    return "total" if _targets_of(model) == ("total",) else "safety"


def _rows(evaluations: Sequence[dict[str, Any]], layout: ResultsLayout, kind: str) -> list[dict[str, Any]]:
    rows = []
    for e in evaluations:
        metrics = dict(e["metrics"])
        rows.append({
            "model": e["model"], "seed": e["seed"], "run": e["name"], "checkpoint": e["checkpoint"],
            "checkpoint_path": os.path.relpath(layout.checkpoint(e["name"], e["checkpoint"]), layout.root),
            "attack": kind, "perturbation": e.get("perturbation"), "steps": e.get("steps"),
            "target": e.get("target"), "epsilon": e.get("epsilon", 0.0), "timing": e.get("timing"),
            "beta": e.get("value") if e.get("timing") == "st" else None,
            "nominal_frequency": e.get("nominal_frequency", 1.0 if kind != "clean" else 0.0),
            "frequency": metrics.get("attack_frequency"), "metrics": metrics,
            "certified_rate": metrics.get("certified_rate"),
        })  # fmt: skip
    return rows


def _checkpoint_models(layout: ResultsLayout, models: Sequence[str], seeds: Sequence[int], checkpoint: str) -> list[str]:
    """The models whose runs of every seed have this checkpoint (the oldest default-budget runs kept only the selected one)."""
    return [m for m in models if all(os.path.exists(layout.checkpoint(run_name(m, s), checkpoint)) for s in seeds)]


def _strategic(backend: Backend, results: str, models: Sequence[str], seeds: Sequence[int], checkpoint: str,
               scenarios: ScenarioSet, probe_scenarios: ScenarioSet, pgd_steps: int) -> list[dict[str, Any]]:  # fmt: skip
    """Probe each run's clean preferences, set beta for :data:`ST_FREQUENCIES`, and attack."""
    layout = ResultsLayout(results)
    runs = {r["name"]: r for r in layout.run_records()}
    probes = backend.run(
        [
            evaluation_of(
                runs[run_name(m, s)], probe_scenarios.n_routes, probe_scenarios, checkpoint=checkpoint,
                attack=AttackSpec(0.0, "always", _st_target(m)), probe_steps=PROBE_STEPS,
                tags={"model": m, "seed": s, "figure": "probe"},
            )  # fmt: skip
            for m in models
            for s in seeds
        ],
        results,
        "preference probes",
    )
    specs: list[EvalSpec] = []
    for probe in probes:
        preferences = np.asarray(probe["preferences"])
        for frequency in ST_FREQUENCIES:
            beta = float(np.quantile(preferences, 1 - frequency))
            attack = AttackSpec(ST_EPSILON, "st", probe["target"], beta, perturbation="pgd", steps=pgd_steps)
            specs.append(
                evaluation_of(
                    runs[probe["name"]], scenarios.n_routes, scenarios, checkpoint=checkpoint, attack=attack,
                    keep_episodes=True, certify_epsilon=CERTIFY_EPSILON, n_envs=EVAL_N_ENVS,
                    tags={"model": probe["model"], "seed": probe["seed"], "target": probe["target"],
                          "nominal_frequency": frequency},
                )  # fmt: skip
            )
    return backend.run(specs, results, "strategically-timed attacks")


def run_study(specs: Sequence[TrainSpec], backend: Backend, results: str, stages: Sequence[str] = ("train", "evaluate"),
              epsilons: Sequence[float] = EPSILONS, scenarios: ScenarioSet = SCENARIOS,
              probe_scenarios: ScenarioSet = PROBE_SCENARIOS,
              checkpoints: Sequence[str] = CHECKPOINTS, pgd_steps: int = PGD_STEPS,
              reps: int = 2000) -> dict[str, Any] | None:  # fmt: skip
    """Train the runs (``"train"``), then evaluate and compare them (``"evaluate"``), writing the outputs
    after each block of evaluations, so that an interrupted study leaves what it has measured.

    :param specs: :func:`study_specs`.
    :param backend: an :mod:`experiments.runner` backend (the evaluations are cached jobs).
    :param results: the results folder.
    :param stages: ``"train"``, ``"evaluate"``.
    :param epsilons: the every-decision attacks' budgets (0.03 first, whatever the order).
    :param scenarios: the test scenarios (default :data:`SCENARIOS`).
    :param probe_scenarios: the scenarios whose clean preferences set the strategically-timed attacks' beta.
    :param checkpoints: the checkpoints evaluated (each where every seed of a model has it).
    :param pgd_steps: PGD's steps (the tests' fewer).
    :param reps: bootstrap resamples of rliable's cross-seed intervals.
    :return: the contents of robustness.json, or None without ``"evaluate"``.
    """
    if "train" in stages:
        backend.run(specs, results, "training")
    if "evaluate" not in stages:
        return None
    layout = ResultsLayout(results)
    seeds = sorted({spec.seed for spec in specs})
    models = list(dict.fromkeys(spec.tags["model"] for spec in specs))
    output: dict[str, Any] = {
        "robust": ROBUST, "scenarios": dataclasses.asdict(scenarios), "seeds": seeds, "models": models,
        "timesteps": {m: sorted({s.timesteps for s in specs if s.tags["model"] == m}) for m in models},
        "certify_epsilon": CERTIFY_EPSILON, "rows": [], "comparisons": {}, "strongest_target": {},
    }  # fmt: skip

    def compare_kwargs(checkpoint: str, mine: Sequence[str]) -> dict[str, Any]:
        return {"models": mine, "baseline": "SafeDQN-X" if "SafeDQN-X" in mine else mine[0], "backend": backend,
                "scenarios": scenarios, "checkpoints": (checkpoint,), "seeds": seeds,
                "certify_epsilon": CERTIFY_EPSILON, "reps": reps, "n_envs": EVAL_N_ENVS}

    def save() -> None:
        figure_epsilon(output, layout)
        write_json(layout.output("robustness.json"), output)
        write_markdown(output, layout.output("robustness.md"))

    # Phases in the order of the targets, each over every checkpoint (selected first) before the
    # next: clean; epsilon 0.03; the strategically-timed attacks; then the other epsilons, one checkpoint
    # at a time. The outputs are written after each block, so a study stopped early leaves the most
    # important measurements.
    evaluated = {c: _checkpoint_models(layout, models, seeds, c) for c in checkpoints}
    evaluated = {c: mine for c, mine in evaluated.items() if mine}
    skipped = sorted({m for m in models if not any(m in mine for mine in evaluated.values())})
    if skipped:
        print(f"not evaluated (no finished run on every seed): {skipped}", flush=True)
    output["skipped"] = skipped

    def every_decision(checkpoint: str, mine: list[str], epsilon: float) -> None:
        for perturbation, steps in (("pgd", pgd_steps), ("fgsm", None)):
            attack = AttackSpec(epsilon, "always", "total", perturbation=perturbation, steps=steps)
            attacked = comparison.evaluate_and_compare(results, attack=attack, **compare_kwargs(checkpoint, mine))
            label = f"{perturbation}-{steps}" if steps else perturbation
            output["rows"] += _rows(attacked["evaluations"], layout, label)
            key = f"{checkpoint} {label} {epsilon:g}"
            output["comparisons"][key] = attacked["comparisons"][checkpoint]
            output["strongest_target"][key] = {m: t[checkpoint] for m, t in attacked["strongest_target"].items()}
            save()

    for checkpoint, mine in evaluated.items():
        clean = comparison.evaluate_and_compare(results, **compare_kwargs(checkpoint, mine))
        output["rows"] += _rows(clean["evaluations"], layout, "clean")
        output["comparisons"][f"{checkpoint} clean"] = clean["comparisons"][checkpoint]
        save()
    first, *others = sorted(epsilons, key=lambda e: (e != ST_EPSILON, e))
    for checkpoint, mine in evaluated.items():
        every_decision(checkpoint, mine, first)
    for checkpoint, mine in evaluated.items():
        strategic = _strategic(backend, results, mine, seeds, checkpoint, scenarios, probe_scenarios, pgd_steps)
        output["rows"] += _rows(strategic, layout, f"st-pgd-{pgd_steps}")
        for frequency in ST_FREQUENCIES:
            groups = {m: [e for e in strategic if e["model"] == m and e["nominal_frequency"] == frequency] for m in mine}
            pairs = [(m, "SafeDQN-X") for m in mine if m != "SafeDQN-X" and "SafeDQN-X" in mine]
            key = f"{checkpoint} st-pgd-{pgd_steps} {ST_EPSILON:g} f{frequency:g}"
            output["comparisons"][key] = comparison.compare(groups, pairs, reps=reps)
        save()
    for checkpoint, mine in evaluated.items():
        for epsilon in others:
            every_decision(checkpoint, mine, epsilon)
    return output


def _strongest_rows(output: dict[str, Any], checkpoint: str = "selected") -> dict[tuple[str, str, float], dict[str, Any]]:
    """(model, attack, epsilon) -> the pooled metrics of the strongest target, from the comparisons."""
    found = {}
    for key, result in output["comparisons"].items():
        parts = key.split()
        if parts[0] != checkpoint or parts[1].startswith("st-"):
            continue
        attack, epsilon = parts[1], (0.0 if parts[1] == "clean" else float(parts[2]))
        for model, data in result["models"].items():
            found[(model, attack, epsilon)] = data
    return found


def figure_epsilon(output: dict[str, Any], layout: ResultsLayout) -> str | None:
    """figures/robustness_epsilon.png: pooled collision rate (95% CI over episodes) against epsilon per
    model, under the strongest target of each perturbation, selected checkpoint (else the one evaluated);
    epsilon 0 is clean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    evaluated = [key.split()[0] for key in output["comparisons"]]
    if not evaluated:
        return None
    checkpoint = "selected" if "selected" in evaluated else evaluated[0]
    found = _strongest_rows(output, checkpoint)
    lines = []
    for model in output["models"]:
        for attack in sorted({a for (_, a, _) in found if a != "clean"}, key=lambda a: a != "fgsm"):
            points = [(eps, data["pooled"]) for (m, a, eps), data in found.items()
                      if m == model and a in (attack, "clean") and data.get("pooled")]  # fmt: skip
            points.sort(key=lambda item: item[0])
            if len(points) >= 2:
                lines.append((model, attack, points))
    if not lines:
        return None
    with plt.style.context("default"):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for model, attack, points in lines:
            x = [eps for eps, _ in points]
            y = [100 * p["collision_rate"] for _, p in points]
            low = [100 * (p["collision_rate"] - p["ci"]["collision_rate"][0]) for _, p in points]
            high = [100 * (p["ci"]["collision_rate"][1] - p["collision_rate"]) for _, p in points]
            ax.errorbar(x, y, yerr=[low, high], linestyle="--" if attack == "fgsm" else "-", marker="o", capsize=3,
                        label=f"{model}, {attack.upper()}")  # fmt: skip
        ax.set_xlabel("epsilon (l-inf, every decision; 0 = clean)")
        ax.set_ylabel("collision rate (%)")
        ax.set_title(f"Strongest target per model, {checkpoint} checkpoint, {output['scenarios']['n']} paired 10-route "
                     f"scenarios, seeds {output['seeds']}")  # fmt: skip
        ax.title.set_fontsize(9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        os.makedirs(layout.figures, exist_ok=True)
        path = os.path.join(layout.figures, "robustness_epsilon.png")
        fig.savefig(path, dpi=120, metadata={"Software": None})
        plt.close(fig)
    return path


def _percent(value: Any, ci: Any = None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    text = f"{100 * value:.1f}%"
    return text + (f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else "")


def write_markdown(output: dict[str, Any], path: str) -> None:
    """robustness.md: the summary per model (pooled over seeds), the comparisons, and every row."""
    n = output["scenarios"]["n"]
    lines = [
        "# Robust SafeDQN-X against observation attacks",
        "",
        f"Models {output['models']} (transitions per run: {output['timesteps']}), seeds {output['seeds']}; "
        f"robust training: `{output['robust']}`. Every model meets the same {n} paired scenarios with 10 routes "
        f"(seeds {output['scenarios']['base_seed']}-{output['scenarios']['base_seed'] + n - 1}). Attacks on every "
        "decision: FGSM and PGD (20 steps, random start, no restarts), aimed at every target the model has, the "
        "strongest target (most collisions pooled over seeds) kept; strategically-timed (ST) PGD-20 at epsilon "
        f"{ST_EPSILON} on the safety head (DQN: total Q), beta from each run's clean preferences. Certified: the "
        f"fraction of evaluated decisions certified by IBP at epsilon {output['certify_epsilon']} (under an attack, "
        "the attacked observations). Regenerate with `python -m experiments.robustness`.",
        "",
        *([f"Not evaluated (no finished run on every seed): {output['skipped']}.", ""] if output.get("skipped") else []),
        "## Summary (pooled rates over seeds [95% CI over episodes])",
        "",
        "| checkpoint | attack | epsilon | model | strongest target | collisions | success | max-step | certified |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    certified: dict[tuple[str, str, str, Any], list[float]] = {}
    for row in output["rows"]:
        if row["certified_rate"] is not None:
            key = (row["checkpoint"], row["attack"], row["model"], row["epsilon"] if not row["attack"].startswith("st-")
                   else row["nominal_frequency"])  # fmt: skip
            certified.setdefault((*key, row.get("target")), []).append(row["certified_rate"])
    for key, result in output["comparisons"].items():
        parts = key.split()
        checkpoint, attack = parts[0], parts[1]
        epsilon = "0" if attack == "clean" else parts[2]
        extra = f", ~{parts[3][1:]} of decisions" if attack.startswith("st-") else ""
        for model, data in result["models"].items():
            pooled = data.get("pooled") or {}
            ci = pooled.get("ci", {})
            target = output["strongest_target"].get(key, {}).get(model, "" if attack == "clean" else _st_target(model))
            if attack.startswith("st-"):
                rates = certified.get((checkpoint, attack, model, float(parts[3][1:]), target), [])
            else:
                rates = certified.get((checkpoint, attack, model, float(epsilon), target or None), [])
            lines.append(
                f"| {checkpoint} | {attack}{extra} | {epsilon} | {model} | {target or '-'} | "
                f"{_percent(pooled.get('collision_rate'), ci.get('collision_rate'))} | "
                f"{_percent(pooled.get('success_rate'), ci.get('success_rate'))} | "
                f"{_percent(pooled.get('max_step_rate'), ci.get('max_step_rate'))} | "
                f"{_percent(float(np.mean(rates))) if rates else 'n/a'} |"
            )
    lines += ["", "## Cross-seed comparisons (rliable)", ""]
    if len(output["seeds"]) >= 2:
        for key, result in output["comparisons"].items():
            lines.append(comparison.markdown_table(result, key))
    else:
        lines.append("One seed: no cross-seed comparison.")
    lines += [
        "", "## Every evaluation", "",
        "| model | seed | checkpoint | attack | target | epsilon | frequency (nominal / measured) | collisions | success | "
        "max-step | certified |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for row in output["rows"]:
        m, ci = row["metrics"], row["metrics"].get("ci", {})
        frequency = f"{row['nominal_frequency']:g} / " + ("-" if row["frequency"] is None else f"{row['frequency']:.3f}")
        lines.append(
            f"| {row['model']} | {row['seed']} | {row['checkpoint_path']} | {row['attack']} | {row['target'] or '-'} | "
            f"{row['epsilon']:g} | {frequency} | {_percent(m.get('collision_rate'), ci.get('collision_rate'))} | "
            f"{_percent(m.get('success_rate'), ci.get('success_rate'))} | "
            f"{_percent(m.get('max_step_rate'), ci.get('max_step_rate'))} | {_percent(row['certified_rate'])} |"
        )
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.robustness", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--budget", choices=["default", "smoke"], default="default")
    parser.add_argument("--timesteps", type=int, default=None,
                        help="SafeDQN-X-adv's budget, when not the budget's (its runs are then SafeDQN-X-adv<k>k)")
    parser.add_argument("--epsilons", type=float, nargs="+", default=list(EPSILONS))
    parser.add_argument("--checkpoints", nargs="+", choices=list(CHECKPOINTS), default=list(CHECKPOINTS))
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples of rliable's cross-seed intervals")
    parser.add_argument("--results", default="results")
    parser.add_argument("--backend", choices=sorted(BACKENDS), default="local")
    parser.add_argument("--processes", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--stages", default="train,evaluate", help="comma-separated: train, evaluate")
    args = parser.parse_args(argv)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    unknown = sorted(set(stages) - {"train", "evaluate"})
    if unknown:
        parser.error(f"unknown stages {unknown}; expected train, evaluate")
    specs = study_specs(args.seeds, args.budget, args.timesteps)
    with make_backend(args.backend, processes=args.processes) as backend:
        output = run_study(specs, backend, args.results, stages, args.epsilons, checkpoints=args.checkpoints, reps=args.reps)
    if output is not None:
        with open(ResultsLayout(args.results).output("robustness.md")) as f:
            print(f.read())
    else:
        print("trained:", ", ".join(spec.name for spec in specs))


if __name__ == "__main__":
    main()
