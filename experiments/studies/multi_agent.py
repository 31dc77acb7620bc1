"""The multi-agent study: shared SafeDQN-X and DQN-X flying every aircraft of a multi-agent FreeFlight
airspace, against a heuristic pilot and a no-resolution baseline, on paired scenarios with 5, 10 and
20 aircraft, clean and with one compromised aircraft per scenario.

    python -m experiments multi_agent --timesteps 400000 --seeds 0 1   # what results/multi_agent.md holds
    python -m experiments multi_agent                          # the YAML's budget (800,000), seeds 0 and 1
    python -m experiments multi_agent --stages train           # only train
    python -m experiments multi_agent --scenarios 100 --aircraft 10 --no-attack   # a quicker evaluation
    python -m experiments multi_agent --stages figures         # redraw the figure from the saved flight

Every training and evaluation is a job of the runner (``--backend local`` or ``ray``), cached and
resumable; the attack on one aircraft per scenario is an ``AttackSpec`` (strategically-timed FGSM,
beta from the model's clean preferences on the validation airspaces). Outputs: ``multi_agent.json``
and ``multi_agent.md`` in ``--report`` (``results``); runs, checkpoints, the evaluation cache,
``multi_agent_scenario.json`` and ``figures/multi_agent_scenario.png`` in ``--results``
(``results/multi_agent``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from experiments.analysis.formatting import percent
from experiments.analysis.multi_agent_metrics import (
    attacked_flights,
    cross_seed,
    cross_seed_markdown,
    evaluation_records,
    flight_metrics,
    paired,
    paired_markdown,
)
from experiments.analysis.robustness import st_target_of
from experiments.figures.common import read_output
from experiments.figures.multi_agent import figure_scenario
from experiments.jobs.evaluation import load_checkpoint
from experiments.jobs.flights import scenario_flight
from experiments.jobs.records import ResultsLayout, record_algorithm
from experiments.jobs.settings import evaluation_env_kwargs, load_settings
from experiments.jobs.specs import AttackSpec, EvalSpec, ScenarioSet, TrainSpec, training_spec
from experiments.studies import networks
from experiments.studies.common import MODELS, ST_EPSILON, add_reps_argument
from experiments.studies.study import Evidence, MissingResults, Phase, Plan, Study

#: Controlled aircraft per airspace in training, and the scaling evaluation's counts.
TRAIN_AIRCRAFT = 10
SCALING_AIRCRAFT = (5, 10, 20)
#: The multi-agent env of training and evaluation: no route traffic (the other aircraft are the
#: traffic), the k = 3 nearest of them; the rest is hyperparams/safedqn.yml's env_kwargs.
MULTI_AGENT_ENV = {"n_aircraft": TRAIN_AIRCRAFT, "n_routes": 0, "observation": "knn", "k_neighbors": 3}
#: Airspaces stepped together in training: 4 x 10 aircraft = 40 rows, with 5 gradient steps per
#: step, keeps the YAML's 2 gradient steps per 16 transitions (one update per 8 transitions).
TRAIN_AIRSPACES = 4
GRADIENT_STEPS = 5
#: The VecEnv of every job, by the name the trained runs' specs hold (experiments.jobs.vec_envs.aircraft_rows).
VEC_ENV = "experiments.multi_agent:aircraft_rows"
#: The shared models (SafeDQN-X with the paper's rule, DQN-X, and DQN-X with SafeDQN's dueling head: the
#: networks study's variant, the control of the same architecture without the safety head), in the order they train.
DUELING = networks.VARIANTS["dueling"]
SHARED_MODELS = ("SafeDQN-X", "DQN-X", *DUELING.models)
#: The pairs compared on the same flights and across seeds (model, baseline).
PAIRS = (("SafeDQN-X", "DQN-X-dueling"), ("SafeDQN-X", "DQN-X"), ("DQN-X-dueling", "DQN-X"))
#: Airspace scenario seeds (flight seeds are airspace seed * n_aircraft + aircraft): validation, test.
VALIDATION_AIRSPACES = (20, 30_000)
TEST_AIRSPACES = 1000
TEST_BASE_SEED = 100_000
SEEDS = (0, 1, 2)
#: Rows of the evaluation VecEnv (airspaces = rows // n_aircraft, played out side by side).
EVAL_ROWS = 1000
#: The attack on one compromised aircraft per scenario (aircraft 0): FGSM with the paper
#: experiments' epsilon, strategically timed with beta the (1 - ATTACK_FREQUENCY) quantile of the
#: model's clean preferences on the validation flights, aimed at SafeDQN's safety head (DQN: its Q).
ATTACK_FREQUENCY = 0.25
ATTACKED_AIRCRAFT = 0
PROBE_STEPS = 60
#: The two baselines that need no training (a pilot with SB3's predict): the repository's heuristic
#: pilot, and the same pilot with no avoidance (straight at the goal at full speed).
PILOT = "freeflight.pilots:HeuristicPilot"
BASELINES = {
    "heuristic pilot": {"k_neighbors": MULTI_AGENT_ENV["k_neighbors"]},
    "straight to goal": {"k_neighbors": MULTI_AGENT_ENV["k_neighbors"], "avoid_distance": 0.0},
}
TARGETS = {"nmac_per_flight": 0.01, "success_per_flight": 0.95}
OUTPUT = "multi_agent.json"
FLIGHT = "multi_agent_scenario.json"


def flights(n_airspaces: int, base_airspace_seed: int, n_aircraft: int) -> ScenarioSet:
    """Every flight of ``n_airspaces`` airspace scenarios as a :class:`ScenarioSet` (the env's own route count)."""
    return ScenarioSet(n_airspaces * n_aircraft, None, base_airspace_seed * n_aircraft)


def run_name(model: str, seed: int) -> str:
    return f"MA-{model}-seed{seed}"


def training_specs(timesteps: int, seeds: Sequence[int] = SEEDS, models: Sequence[str] = SHARED_MODELS) -> list[TrainSpec]:
    """Every model on every seed, with the YAML's settings and the multi-agent env."""
    rows = TRAIN_AIRSPACES * TRAIN_AIRCRAFT
    eval_every = 100_000 if timesteps % 100_000 == 0 else timesteps // 4
    specs = []
    for seed in seeds:
        for model in models:
            definition = MODELS[DUELING.models.get(model, model)]
            spec = training_spec(
                run_name(model, seed),
                definition.algorithm,
                timesteps,
                seed,
                validation=flights(*VALIDATION_AIRSPACES, TRAIN_AIRCRAFT),
                eval_every=eval_every,
                env_kwargs=MULTI_AGENT_ENV,
                hyperparameters={**definition.hyperparameters, "gradient_steps": GRADIENT_STEPS},
                tags={"model": model, "aircraft": TRAIN_AIRCRAFT},
            )
            spec = dataclasses.replace(spec, n_envs=rows, vec_env=VEC_ENV, validation_n_envs=100)
            specs.append(DUELING.change(spec) if model in DUELING.models else spec)
    return specs


def evaluation_env(record: Mapping[str, Any] | None) -> dict[str, Any]:
    """The evaluation env's settings (without ``n_aircraft``): a trained model's observation settings with
    the env's default reward; for the baselines (``record`` None), absolute positions (what the pilot reads)."""
    env = dict(MULTI_AGENT_ENV) if record is None else evaluation_env_kwargs(record["env"])
    env.pop("n_aircraft", None)
    if record is None:
        env["relative_positions"] = False
    return env


def evaluation_spec(
    name: str,
    seed: int | None,
    record: Mapping[str, Any] | None,
    n_aircraft: int,
    n_scenarios: int,
    attack: AttackSpec | None = None,
    checkpoint: str = "selected",
    timed: bool = False,
    **tags: Any,
) -> EvalSpec:
    """Every flight of ``n_scenarios`` test airspaces of ``n_aircraft``, played out side by side, by a
    trained run's ``checkpoint`` (``record``) or a baseline pilot (``record`` None), clean or under ``attack``."""
    airspaces = max(1, min(n_scenarios, EVAL_ROWS // n_aircraft))
    player: dict[str, Any] = (
        {"run": name.replace(" ", "-"), "algorithm": PILOT, "pilot": BASELINES[name]}
        if record is None
        else {"run": record["name"], "algorithm": record["algorithm"]}
    )
    return EvalSpec(
        **player,
        env_kwargs={**evaluation_env(record), "n_aircraft": n_aircraft},
        scenarios=flights(n_scenarios, TEST_BASE_SEED, n_aircraft),
        n_envs=airspaces * n_aircraft,
        attack=attack,
        checkpoint=checkpoint,
        timed=timed,
        keep_episodes=True,
        keep_scenarios=True,
        vec_env=VEC_ENV,
        tags={"model": name, "seed": seed, "aircraft": n_aircraft, **tags},
    )


def attack_target(record: Mapping[str, Any]) -> str:
    """The head an attack on a run aims at: its safety head where it has one, else its Q."""
    return st_target_of(record_algorithm(dict(record)))


def probe_spec(model: str, seed: int, record: Mapping[str, Any], n_aircraft: int = TRAIN_AIRCRAFT) -> EvalSpec:
    """The model's clean preferences over :data:`PROBE_STEPS` decisions of the validation airspaces of
    ``n_aircraft``, on the scores an attack on it aims at (:func:`attack_target`)."""
    n_airspaces, base = VALIDATION_AIRSPACES
    return EvalSpec(
        run=record["name"],
        algorithm=record["algorithm"],
        env_kwargs={**evaluation_env(record), "n_aircraft": n_aircraft},
        scenarios=flights(n_airspaces, base, n_aircraft),
        n_envs=n_airspaces * n_aircraft,
        attack=AttackSpec(0.0, "always", attack_target(record)),
        probe_steps=PROBE_STEPS,
        probe_seed=base,
        vec_env=VEC_ENV,
        tags={"model": model, "seed": seed},
    )


def attack_beta(probe: Mapping[str, Any]) -> float:
    """The strategically-timed attack's beta: the (1 - :data:`ATTACK_FREQUENCY`) quantile of the probed preferences."""
    return float(np.quantile(probe["preferences"], 1 - ATTACK_FREQUENCY))


def add_evaluation_arguments(parser: argparse.ArgumentParser, aircraft: Sequence[int], output: str) -> None:
    """The options of a multi-agent study's evaluation: scenarios, aircraft counts, the attack, the report
    folder of ``output`` (and its Markdown), and the bootstrap resamples."""
    parser.add_argument("--scenarios", type=int, default=TEST_AIRSPACES, help="paired airspace scenarios per aircraft count")
    parser.add_argument("--aircraft", type=int, nargs="+", default=list(aircraft))
    parser.add_argument("--no-attack", action="store_true", help="skip the attack on one aircraft per scenario")
    parser.add_argument("--report", default="results", help=f"folder of {output} and its .md")
    add_reps_argument(parser)


def _line(entry: Mapping[str, Any]) -> str:
    group = "" if entry["attack"] is None else f" ({entry['attack']['flights']}, attacked)"
    seed = "" if entry["seed"] is None else f" seed {entry['seed']}"
    return (
        f"{entry['model']}{seed}, {entry['aircraft']} aircraft{group}: NMAC {100 * entry['nmac_per_flight']:.2f}%, "
        f"success {100 * entry['success_per_flight']:.1f}%, conflict {100 * entry['conflict_rate']:.3f}%, "
        f"completed/1000 steps {entry['flights_completed_per_1000_env_steps']:.2f}, largest cluster {entry['largest_cluster']}"
    )


def entries_of(
    evaluations: Sequence[Mapping[str, Any]],
    models: Sequence[str],
    seeds: Sequence[int],
    aircraft: Sequence[int],
    reps: int = 2000,
) -> dict[str, Any]:
    """Every player's metrics per aircraft count (the baselines, then each model's seeds, each attack after
    its clean entries), each pair of :data:`PAIRS` on the same flights, and across seeds (``reps`` bootstrap resamples)."""
    clean = {(e["model"], e["seed"], e["aircraft"]): e for e in evaluations if e["spec"].get("attack") is None}
    attacked = {(e["model"], e["seed"]): e for e in evaluations if e["spec"].get("attack") is not None}
    players: list[tuple[str, int | None]] = [(name, None) for name in BASELINES]
    players += [(model, seed) for model in models for seed in seeds]
    entries: list[dict[str, Any]] = []
    records: dict[tuple[str, int, int], Any] = {}
    for name, seed in players:
        for n in aircraft:
            if (name, seed, n) not in clean:
                continue
            flown, summaries = evaluation_records(clean[(name, seed, n)])
            if seed is not None:
                records[(name, seed, n)] = flown
            entries.append({"model": name, "seed": seed, "aircraft": n, "attack": None, **flight_metrics(flown, summaries, n)})
        if (name, seed) in attacked:
            evaluation = attacked[(name, seed)]
            flown, summaries = evaluation_records(evaluation)
            n = evaluation["aircraft"]
            attack = {
                "target": evaluation["target"],
                "beta": evaluation["value"],
                "epsilon": evaluation["epsilon"],
                "aircraft": evaluation["attacked_aircraft"],
                "nominal_frequency": ATTACK_FREQUENCY,
            }
            hit = attacked_flights(evaluation)
            for group, mask in (("attacked aircraft", hit), ("other aircraft", ~hit)):
                entries.append(
                    {
                        "model": name,
                        "seed": seed,
                        "aircraft": n,
                        "attack": {**attack, "flights": group},
                        **flight_metrics(flown, summaries, n, mask),
                    }
                )
    comparisons = paired({key: flown for key, flown in records.items() if key[1] in seeds and key[2] in aircraft}, PAIRS)
    return {"entries": entries, "comparisons": comparisons, "cross_seed": cross_seed(entries, PAIRS, reps)}


def run_summary(record: Mapping[str, Any]) -> dict[str, Any]:
    """A finished run's wall-clock and its selected checkpoint's validation point."""
    selected = next(point for point in record["curve"] if point["timesteps"] == record["selected"]["timesteps"])
    return {
        "run": record["name"],
        "seconds": record["seconds"],
        "timesteps": record["timesteps"],
        "selected_timesteps": selected["timesteps"],
        "selected_success": selected["success_rate"],
        "selected_collision": selected["collision_rate"],
    }


def target_verdicts(data: Mapping[str, Any], budget: Mapping[str, Any]) -> list[str]:
    """Each target the study was set, met or not, with the numbers."""
    verdicts = []
    safe = [
        e for e in data["entries"] if e["model"] == "SafeDQN-X" and e["aircraft"] == TRAIN_AIRCRAFT and e["attack"] is None
    ]
    for e in safe:
        nmac, success = e["nmac_per_flight"], e["success_per_flight"]
        verdicts.append(
            f"seed {e['seed']}: NMAC {_pct(nmac, e['ci']['nmac_per_flight'], 2)} per flight, target <= 1.0%: "
            f"{'met' if nmac <= TARGETS['nmac_per_flight'] else f'missed by {100 * (nmac - 0.01):.2f} pp'}; success "
            f"{_pct(success, e['ci']['success_per_flight'])}, target >= 95%: "
            f"{'met' if success >= TARGETS['success_per_flight'] else f'missed by {100 * (0.95 - success):.1f} pp'}"
        )
    for c in data["comparisons"]:
        if c["aircraft"] == TRAIN_AIRCRAFT and c["model"] == "SafeDQN-X":
            high = c["nmac_per_flight"]["ci"][1]
            verdicts.append(
                f"seed {c['seed']}: safer than {c['baseline']} (NMAC difference's interval below 0): "
                f"{'met' if high < 0 else 'not met'} "
                f"({100 * c['nmac_per_flight']['difference']:+.2f} pp, interval upper end {100 * high:+.2f} pp)"
            )
    # The protocol the study was set (written as the results committed with it write it).
    verdicts.append(
        f"protocol: {budget['scenarios']} scenarios (target: 1000), {len(budget['seeds'])} seed(s) (target: 3), aircraft "
        f"{list(budget['aircraft'])} (target: 5, 10, 20), training {budget['timesteps']:,} transitions per model"
    )
    return verdicts


def _pct(value: float | None, ci: Sequence[float] | None = None, digits: int = 1) -> str:
    return percent(value, ci, digits, missing="-")


def _names(models: Sequence[str]) -> str:
    return models[0] if len(models) == 1 else ", ".join(models[:-1]) + " and " + models[-1]


def markdown(data: Mapping[str, Any]) -> str:
    """multi_agent.md from multi_agent.json."""
    budget = data["budget"]
    baselines = set(BASELINES)
    models = list(dict.fromkeys(str(e["model"]) for e in data["entries"] if e["model"] not in baselines))
    lines = [
        f"# Multi-agent FreeFlight: shared {_names(models)} against the baselines",
        "",
        f"Written by `{data['command']}`. Training: {budget['timesteps']:,} transitions per model (all aircraft "
        f"rows together), seeds {budget['seeds']}, {TRAIN_AIRCRAFT} aircraft, no route traffic, k = 3. "
        f"Evaluation: {budget['scenarios']} paired airspace scenarios per aircraft count (every flight of each), "
        "the env's default reward; intervals are 95% bootstrap intervals resampling scenarios. Trained by "
        f"`{budget['training_command']}`; each model is its run's selected checkpoint (best validation score).",
        "",
        "| run | training wall-clock (s) | selected checkpoint (transitions) | its validation success / NMAC |",
        "|---|---|---|---|",
        *(
            f"| {r['run']} | {r['seconds']:.0f} | {r['selected_timesteps']:,} | "
            f"{_pct(r['selected_success'])} / {_pct(r['selected_collision'])} |"
            for r in budget["runs"]
        ),
        "",
        "| model | seed | aircraft | NMAC / flight | success / flight | max-step / flight | conflict rate | "
        "completed / 1000 env steps | largest cluster (max, mean) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for e in data["entries"]:
        if e["attack"] is not None:
            continue
        ci = e["ci"]
        lines.append(
            f"| {e['model']} | {'-' if e['seed'] is None else e['seed']} | {e['aircraft']} | "
            f"{_pct(e['nmac_per_flight'], ci['nmac_per_flight'], 2)} | "
            f"{_pct(e['success_per_flight'], ci['success_per_flight'])} | "
            f"{_pct(e['max_step_per_flight'])} | {_pct(e['conflict_rate'], ci['conflict_rate'], 3)} | "
            f"{e['flights_completed_per_1000_env_steps']:.2f} | {e['largest_cluster']}, {e['mean_largest_cluster']:.2f} |"
        )
    attacked = [e for e in data["entries"] if e["attack"] is not None]
    if attacked:
        lines += [
            "",
            f"One compromised aircraft per scenario ({TRAIN_AIRCRAFT} aircraft; aircraft {ATTACKED_AIRCRAFT}): FGSM "
            f"epsilon {ST_EPSILON}, strategically timed (beta: the {1 - ATTACK_FREQUENCY:.2f} quantile of the "
            "model's clean preferences), on SafeDQN's safety head and DQN's Q.",
            "",
            "| model | seed | flights | NMAC / flight | success / flight | conflict rate | attack frequency | beta |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for e in attacked:
            lines.append(
                f"| {e['model']} | {e['seed']} | {e['attack']['flights']} | "
                f"{_pct(e['nmac_per_flight'], e['ci']['nmac_per_flight'], 2)} | "
                f"{_pct(e['success_per_flight'], e['ci']['success_per_flight'])} | {_pct(e['conflict_rate'], None, 3)} | "
                f"{_pct(e['attack_frequency'])} | {e['attack']['beta']:.4g} |"
            )
    lines += paired_markdown(data["comparisons"], "###") + cross_seed_markdown(data["cross_seed"], "###")
    # The targets' heading, as the results committed with the study write it.
    lines += ["", "Targets (shared SafeDQN-X, 10 aircraft):", ""]
    for line in data["targets"]:
        lines.append(f"- {line}")
    return "\n".join(lines) + "\n"


class MultiAgentStudy(Study):
    __doc__ = __doc__
    name = "multi_agent"
    results = os.path.join("results", "multi_agent")
    seeds = SEEDS

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--timesteps", type=int, default=None, help="training transitions per model (the YAML's by default)"
        )
        parser.add_argument("--models", nargs="+", default=list(SHARED_MODELS), choices=list(SHARED_MODELS))
        add_evaluation_arguments(parser, SCALING_AIRCRAFT, OUTPUT)

    def check(self, parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
        args.timesteps = args.timesteps or load_settings("safedqn").n_timesteps

    def output_folder(self, args: argparse.Namespace) -> str:
        return str(args.report)

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        return training_specs(args.timesteps, args.seeds, args.models)

    def trained(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> list[tuple[str, int, dict[str, Any]]]:
        """(model, seed, run record) of every run to evaluate, seed by seed."""
        return [(m, s, runs[run_name(m, s)]) for s in args.seeds for m in SHARED_MODELS if m in args.models]

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        trained = self.trained(args, runs)
        players: list[tuple[str, int | None, dict[str, Any] | None]] = [(name, None, None) for name in BASELINES]
        players += [(model, seed, record) for model, seed, record in trained]
        yield Phase(
            "clean flights",
            [evaluation_spec(name, seed, record, n, args.scenarios) for name, seed, record in players for n in args.aircraft],
        )
        if args.no_attack or not trained:
            return
        probes = yield Phase("preference probes", [probe_spec(model, seed, record) for model, seed, record in trained])
        attacks = []
        for (model, seed, record), probe in zip(trained, probes, strict=True):
            attack = AttackSpec(ST_EPSILON, "st", attack_target(record), attack_beta(probe), aircraft=ATTACKED_AIRCRAFT)
            attacks.append(evaluation_spec(model, seed, record, TRAIN_AIRCRAFT, args.scenarios, attack))
        yield Phase("one attacked aircraft", attacks)

    def measure(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> dict[str, Any]:
        name = run_name("SafeDQN-X", args.seeds[0])
        if name not in runs:
            return {}
        model = load_checkpoint(args.results, name, runs[name]["algorithm"])
        flight = scenario_flight(model, evaluation_env(runs[name]), TRAIN_AIRCRAFT, TEST_BASE_SEED)
        # Into --results, beside the runs (the outputs are written relative to the report folder).
        path = os.path.relpath(ResultsLayout(args.results).output(FLIGHT), self.output_folder(args))
        return {path: {"seed": args.seeds[0], **flight}}

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        return (OUTPUT,)

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        data = entries_of(evidence.evaluations, list(args.models), list(args.seeds), list(args.aircraft), args.reps)
        for entry in data["entries"]:
            print(_line(entry), flush=True)
        budget: dict[str, Any] = {
            "timesteps": args.timesteps,
            "seeds": list(args.seeds),
            "scenarios": args.scenarios,
            "aircraft": list(args.aircraft),
        }
        budget["training_command"] = (
            f"python -m experiments.multi_agent --timesteps {args.timesteps} --seeds {' '.join(map(str, args.seeds))} "
            f"--models {' '.join(args.models)} --stages train"
        )
        budget["runs"] = [run_summary(evidence.runs[run_name(m, s)]) for s in args.seeds for m in args.models]
        data = {"command": args.command, "budget": budget, **data}
        data["targets"] = target_verdicts(data, budget)
        return {OUTPUT: data}

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        return {"multi_agent.md": markdown(outputs[OUTPUT])}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        flight = read_output(results, FLIGHT)
        if not flight:
            raise MissingResults(
                f"{results} has no {FLIGHT}, the flight the figure is drawn from: the evaluate stage writes it "
                "(python -m experiments multi_agent --stages evaluate)"
            )
        title = (
            f"shared SafeDQN-X, {flight['n_aircraft']} aircraft, scenario {flight['airspace_seed']} (seed {flight['seed']})"
        )
        return [figure_scenario(flight, results, title)]


STUDY = MultiAgentStudy()
