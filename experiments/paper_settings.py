"""The paper's training settings at the paper's budget, and one change at a time from them to ours (issue 15.3).

The paper's settings, for SafeDQN-X and DQN-X: absolute positions and the sparse reward (no
progress shaping), the env's (DESIGN's) conflict penalty, residual hidden layers, and a learning
rate of 1e-4 decayed by 0.9999 (:data:`PAPER_LEARNING_RATE`, read as every 80 transitions, about an
episode). Ours are hyperparams/safedqn.yml's: relative positions, the progress shaping, the
paper-scale conflict penalty, plain layers and a constant 3e-4. Each ablation run starts from the
paper's settings and takes one of ours (:data:`CHANGES`); the run with all of ours is the paper
study's (``results/paper``, the same names and specs, so it is reused). ``--without`` adds the
opposite runs: all of ours but one (``<model>-without-<change>``), for instance the shaping's effect
on a model that learns (issue 15.7, path length).

    python -m experiments.paper_settings [--budget paper] [--seeds 0 1] [--results results/paper]
                                         [--changes relative shaping conflict plain lr] [--without shaping]
                                         [--stages train,evaluate]

Outputs in ``--results``: paper_settings.json, paper_settings.md and figures/paper_settings_curves.png
(``--name`` changes the stem: a study of other seeds beside the committed one).
Every run is resumable; the evaluation takes the runs that have finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Sequence
from typing import Any

from experiments import comparison
from experiments.cli import add_backend_arguments, backend_from_arguments, parse_stages
from experiments.networks import residual_policy_kwargs
from experiments.paper import Budget, budgets, run_name, training_specs
from experiments.records import ResultsLayout, write_json
from experiments.runner import Backend
from experiments.settings import load_settings
from experiments.specs import ScenarioSet, TrainSpec

#: The paper's "learning rate 0.0001, learning rate decay 0.9999" (experiments.schedules).
PAPER_LEARNING_RATE = {"schedule": "exponential", "initial": 1e-4, "decay": 0.9999, "every": 80}
#: The training env settings in which ours differ from the paper's (the env's defaults are the paper's).
ENV_CHANGES = {"relative": "relative_positions", "shaping": "progress_reward", "conflict": "conflict_penalty"}
#: Each change from the paper's settings to ours: its name, and what it is.
CHANGES = {
    "relative": "relative positions",
    "shaping": "progress shaping",
    "conflict": "paper-scale conflict penalty",
    "plain": "plain hidden layers",
    "lr": "constant learning rate 3e-4",
}
MODELS = ("DQN-X", "SafeDQN-X")
SCENARIOS = ScenarioSet(1000, 10, 200_000)


def setting_name(model: str, changes: Sequence[str] | None) -> str:
    """``<model>-papersettings`` for the paper's settings, ``-papersettings-<change>`` with one of ours,
    and the paper study's ``<model>`` for ours (None)."""
    if changes is None:
        return model
    return f"{model}-papersettings" + "".join(f"-{change}" for change in changes)


def without_name(model: str, change: str) -> str:
    """``<model>-without-<change>``: our settings but the paper's for ``change``."""
    return f"{model}-without-{change}"


def without_spec(spec: TrainSpec, change: str) -> TrainSpec:
    """The paper study's run ``spec`` (our settings) with the paper's setting for ``change`` only."""
    if change not in CHANGES:
        raise ValueError(f"unknown change {change!r}; choose from {list(CHANGES)}")
    ablated = paper_spec(spec, [kept for kept in CHANGES if kept != change])
    name = without_name(spec.tags["model"], change)
    return dataclasses.replace(ablated, name=run_name(name, spec.seed),
                               tags={**ablated.tags, "model": name, "setting": f"ours without {CHANGES[change]}"})  # fmt: skip


def paper_spec(spec: TrainSpec, kept: Sequence[str] = ()) -> TrainSpec:
    """The paper study's run ``spec`` (our settings) with the paper's settings, except the changes ``kept``."""
    unknown = sorted(set(kept) - set(CHANGES))
    if unknown:
        raise ValueError(f"unknown changes {unknown}; choose from {list(CHANGES)}")
    yaml = load_settings("safedqn")
    missing = sorted(setting for change, setting in ENV_CHANGES.items() if setting not in yaml.env_kwargs)
    if missing:
        raise ValueError(f"hyperparams/safedqn.yml no longer sets {missing}: the ablation has nothing to change")
    env = {key: value for key, value in spec.env_kwargs.items() if key not in ENV_CHANGES.values()}
    env.update({ENV_CHANGES[change]: yaml.env_kwargs[ENV_CHANGES[change]] for change in kept if change in ENV_CHANGES})
    hyperparameters = dict(spec.hyperparameters)
    if "plain" not in kept:
        hyperparameters["policy_kwargs"] = residual_policy_kwargs(spec.algorithm, hyperparameters["policy_kwargs"])
    if "lr" not in kept:
        hyperparameters["learning_rate"] = PAPER_LEARNING_RATE
    model = spec.tags["model"]
    name = setting_name(model, kept)
    return dataclasses.replace(spec, name=run_name(name, spec.seed), env_kwargs=env, hyperparameters=hyperparameters,
                               tags={**spec.tags, "model": name, "setting": _label(kept)})  # fmt: skip


def _label(kept: Sequence[str] | None) -> str:
    if kept is None:
        return "ours"
    return "paper's settings" + "".join(f" + {CHANGES[change]}" for change in kept)


def study_specs(
    seeds: Sequence[int], budget: str | Budget = "paper", changes: Sequence[str] = tuple(CHANGES),
    without: Sequence[str] = (),
) -> list[TrainSpec]:
    """Our settings (the paper study's runs), the paper's, and the paper's with each one change, per model and seed;
    then ours without each change in ``without``."""  # fmt: skip
    base = dataclasses.replace(budgets()[budget] if isinstance(budget, str) else budget, seeds=tuple(seeds))
    ours = training_specs(base, models=MODELS, k_curves=False)
    specs = list(ours)
    for kept in [(), *((change,) for change in changes)]:
        specs += [paper_spec(spec, kept) for spec in ours]
    for change in without:
        specs += [without_spec(spec, change) for spec in ours]
    return specs


def run_study(specs: Sequence[TrainSpec], backend: Backend, results: str, stages: Sequence[str] = ("train", "evaluate"),
              scenarios: ScenarioSet = SCENARIOS, reps: int = 2000,
              name: str = "paper_settings") -> dict[str, Any] | None:  # fmt: skip
    """Train the runs, then evaluate the settings whose runs have all finished, each model against its
    version with our settings."""
    if "train" in stages:
        backend.run(specs, results, "training")
    if "evaluate" not in stages:
        return None
    layout = ResultsLayout(results)
    seeds = sorted({spec.seed for spec in specs})
    finished = {record["name"] for record in layout.run_records()}
    settings = list(dict.fromkeys(spec.tags["model"] for spec in specs))
    done = [m for m in settings if all(run_name(m, s) in finished for s in seeds)]
    output: dict[str, Any] = {
        "scenarios": dataclasses.asdict(scenarios), "seeds": seeds, "timesteps": sorted({s.timesteps for s in specs}),
        "settings": {m: next(s.tags.get("setting", "ours") for s in specs if s.tags["model"] == m) for m in settings},
        "not_finished": [m for m in settings if m not in done], "comparisons": {},
    }  # fmt: skip
    for model in MODELS:
        mine = [m for m in done if m == model or m.startswith((f"{model}-papersettings", f"{model}-without-"))]
        if model in mine and len(mine) > 1:
            result = comparison.evaluate_and_compare(
                results, mine, model, backend, scenarios, ("selected",), seeds=seeds, reps=reps,
            )  # fmt: skip
            output["comparisons"][model] = result["comparisons"]["selected"]
    from experiments.figures import figure_learning_curves

    os.makedirs(layout.figures, exist_ok=True)
    paper_models = tuple(setting_name(m, ()) for m in MODELS if setting_name(m, ()) in done)
    figure_learning_curves(results, (*paper_models, *MODELS), f"{name}_curves.png")
    write_json(layout.output(f"{name}.json"), output)
    changes = [c for c in CHANGES if any(setting_name(m, (c,)) in settings for m in MODELS)]
    without = [c for c in CHANGES if any(without_name(m, c) in settings for m in MODELS)]
    command = " ".join([
        "python -m experiments.paper_settings --seeds", *map(str, seeds), "--changes", *changes,
        *(["--without", *without] if without else []), *(["--name", name] if name != "paper_settings" else []),
    ])  # fmt: skip
    lines = [
        "# The paper's training settings, and one change at a time to ours", "",
        f"{output['timesteps']} transitions per run, seeds {seeds}, selected checkpoints, {scenarios.n} paired "
        f"{scenarios.n_routes}-route scenarios. Settings: "
        + "; ".join(f"`{m}`: {label}" for m, label in output["settings"].items())
        + ". Each model is compared with its version with our settings (rliable, across seeds). "
        f"Regenerate with `{command}`.", "",
        *([f"Not finished on every seed yet: {output['not_finished']}.", ""] if output["not_finished"] else []),
    ]  # fmt: skip
    comparison.write_markdown(layout.output(f"{name}.md"), lines, output["comparisons"])
    return output


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.paper_settings", description=__doc__.splitlines()[0])
    parser.add_argument("--budget", choices=sorted(budgets()), default="paper")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--changes", nargs="*", choices=list(CHANGES), default=list(CHANGES),
                        help="the paper's settings with one of ours each (default: all five)")
    parser.add_argument("--without", nargs="*", choices=list(CHANGES), default=[],
                        help="our settings with the paper's for one of these each")
    parser.add_argument("--results", default=os.path.join("results", "paper"))
    parser.add_argument("--stages", default="train,evaluate", help="comma-separated: train, evaluate")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples of rliable's cross-seed intervals")
    parser.add_argument("--name", default="paper_settings", help="output file stem in --results (<name>.json, <name>.md)")
    add_backend_arguments(parser)
    args = parser.parse_args(argv)
    stages = parse_stages(parser, args.stages, ("train", "evaluate"))
    specs = study_specs(args.seeds, args.budget, args.changes, args.without)
    with backend_from_arguments(parser, args) as backend:
        run_study(specs, backend, args.results, stages, reps=args.reps, name=args.name)
    path = ResultsLayout(args.results).output(f"{args.name}.md")
    if os.path.exists(path):
        with open(path) as f:
            print(f.read())


if __name__ == "__main__":
    main()
