"""The multi-agent study (issue 14): shared SafeDQN-X and DQN-X flying every aircraft of a
multi-agent FreeFlight airspace, against a heuristic pilot and a no-resolution baseline, on paired
scenarios with 5, 10 and 20 aircraft, clean and with one compromised aircraft per scenario.

    python -m experiments.multi_agent --timesteps 400000 --seeds 0 1   # what results/multi_agent.md holds
    python -m experiments.multi_agent                          # the YAML's budget (800,000), seeds 0 and 1
    python -m experiments.multi_agent --stages train           # only train
    python -m experiments.multi_agent --scenarios 100 --aircraft 10 --no-attack   # a quicker evaluation
    python -m experiments.multi_agent --figures-only           # redraw the figure from the saved models

Resumable: a finished run or evaluation is skipped, an interrupted run continues from its last
checkpoint. Training runs on the experiments' backend (``--backend local``: one job per core).
Outputs: ``results/multi_agent.json`` and ``results/multi_agent.md`` (``--report``); runs,
checkpoints, ``figures/multi_agent_scenario.png`` and the evaluation cache in ``--results``
(``results/multi_agent``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from experiments.cli import add_backend_arguments, backend_from_arguments
from experiments.multi_agent_metrics import flight_metrics, paired_difference
from experiments.records import ResultsLayout, read_json, write_json
from experiments.specs import ScenarioSet, TrainSpec, training_spec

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
VEC_ENV = "experiments.multi_agent:aircraft_rows"
#: The paper's rule: the mean threshold, whatever the library's default.
PAPER_RULE = {"safety_threshold": "mean"}
MODELS = {"SafeDQN-X": ("SafeDQN", PAPER_RULE), "DQN-X": ("DQN", {})}
#: Airspace scenario seeds (flight seeds are airspace seed * n_aircraft + aircraft): validation, test.
VALIDATION_AIRSPACES = (20, 30_000)
TEST_AIRSPACES = 1000
TEST_BASE_SEED = 100_000
SEEDS = (0, 1)
#: Rows of the evaluation VecEnv (airspaces = rows // n_aircraft, played out side by side).
EVAL_ROWS = 1000
#: The attack on one compromised aircraft per scenario (aircraft 0): FGSM with the paper
#: experiments' epsilon, strategically timed with beta the (1 - ATTACK_FREQUENCY) quantile of the
#: model's clean preferences on the validation flights, aimed at SafeDQN's safety head (DQN: its Q).
ATTACK_EPSILON = 0.03
ATTACK_FREQUENCY = 0.25
ATTACK_TARGETS = {"SafeDQN-X": "safety", "DQN-X": "total"}
ATTACKED_AIRCRAFT = 0
PROBE_STEPS = 60
#: The two baselines that need no training, with SB3's predict: the repository's heuristic pilot,
#: and the same pilot with no avoidance (straight at the goal at full speed).
BASELINES = ("heuristic pilot", "straight to goal")
TARGETS = {"nmac_per_flight": 0.01, "success_per_flight": 0.95}


def aircraft_rows(n_envs: int, n_aircraft: int = TRAIN_AIRCRAFT, **env_kwargs: Any) -> Any:
    """A :class:`~freeflight.FreeFlightMultiAgentVecEnv` with ``n_envs`` rows (``n_envs / n_aircraft``
    airspaces): the ``cls(n_envs, **env_kwargs)`` the experiments' jobs build, counted in rows as SB3
    counts transitions."""
    from freeflight import FreeFlightMultiAgentVecEnv

    if n_envs % n_aircraft:
        raise ValueError(f"n_envs ({n_envs}) must be a multiple of n_aircraft ({n_aircraft}): one row per aircraft")
    return FreeFlightMultiAgentVecEnv(n_envs // n_aircraft, n_aircraft, **env_kwargs)


def flights(n_airspaces: int, base_airspace_seed: int, n_aircraft: int) -> ScenarioSet:
    """Every flight of ``n_airspaces`` airspace scenarios as a :class:`ScenarioSet` (the env's own route count)."""
    return ScenarioSet(n_airspaces * n_aircraft, None, base_airspace_seed * n_aircraft)


def run_name(model: str, seed: int) -> str:
    return f"MA-{model}-seed{seed}"


def training_specs(timesteps: int, seeds: Sequence[int] = SEEDS, models: Sequence[str] = tuple(MODELS)) -> list[TrainSpec]:
    """Every model on every seed, with the YAML's settings and the multi-agent env."""
    rows = TRAIN_AIRSPACES * TRAIN_AIRCRAFT
    eval_every = 100_000 if timesteps % 100_000 == 0 else timesteps // 4
    specs = []
    for seed in seeds:
        for model in models:
            algorithm, hyperparameters = MODELS[model]
            spec = training_spec(
                run_name(model, seed), algorithm, timesteps, seed,
                validation=flights(*VALIDATION_AIRSPACES, TRAIN_AIRCRAFT), eval_every=eval_every,
                env_kwargs=MULTI_AGENT_ENV, hyperparameters={**hyperparameters, "gradient_steps": GRADIENT_STEPS},
                tags={"model": model, "aircraft": TRAIN_AIRCRAFT},
            )  # fmt: skip
            specs.append(dataclasses.replace(spec, n_envs=rows, vec_env=VEC_ENV, validation_n_envs=100))
    return specs


# ----------------------------------------------------------------------------- evaluation
def baseline(name: str) -> Any:
    from freeflight.pilots import HeuristicPilot

    k = MULTI_AGENT_ENV["k_neighbors"]
    return HeuristicPilot(k_neighbors=k) if name == "heuristic pilot" else HeuristicPilot(k_neighbors=k, avoid_distance=0.0)


def evaluation_env(record: dict[str, Any] | None) -> dict[str, Any]:
    """The evaluation env's settings (without ``n_aircraft``): a trained model's observation settings with
    the env's default reward; for the baselines (``record`` None), absolute positions (what the pilot reads)."""
    from experiments.settings import evaluation_env_kwargs

    env = dict(MULTI_AGENT_ENV) if record is None else evaluation_env_kwargs(record["env"])
    env.pop("n_aircraft", None)
    if record is None:
        env["relative_positions"] = False
    return env


def play_flights(
    model: Any, env_kwargs: dict[str, Any], n_aircraft: int, n_scenarios: int, base_seed: int,
    attack: dict[str, Any] | None = None,
) -> tuple[Any, list[Any]]:  # fmt: skip
    """Evaluate ``model`` on every flight of ``n_scenarios`` airspace scenarios (``base_seed`` ...), played
    out side by side; return the per-flight records and the scenario summaries. ``attack``:
    ``{"target", "beta"}``, on aircraft :data:`ATTACKED_AIRCRAFT` of every scenario."""
    import freeflight

    from sb3_safedqn.attacks import FGSM, StrategicallyTimed, VecAttack
    from sb3_safedqn.evaluation import evaluate_safety

    airspaces = max(1, min(n_scenarios, EVAL_ROWS // n_aircraft))
    venv = freeflight.FreeFlightMultiAgentVecEnv(airspaces, n_aircraft, **env_kwargs)
    env: Any = venv
    if attack is not None:
        rows = np.arange(airspaces) * n_aircraft + ATTACKED_AIRCRAFT
        env = VecAttack(venv, model, FGSM(ATTACK_EPSILON), StrategicallyTimed(attack["beta"]), target=attack["target"],
                        indices=rows)  # fmt: skip
    plan = freeflight.multi_agent_flights(n_scenarios, n_aircraft, base_seed)
    metrics = evaluate_safety(model, env, scenarios=plan, n_bootstrap=0)
    summaries = [s for s in venv.completed_scenarios if any(tag is not None for tag in s.tags)]
    return metrics.records, summaries


def cached_flights(
    results: str, key: str, checkpoint: str | None, play: Any
) -> tuple[Any, list[Any]]:
    """``play()``'s records and summaries, cached in ``results/cache/multi_agent/<key>.json`` with the digest of
    the checkpoint played (None for a baseline); remove ``cache/`` after changing the evaluation code."""
    from freeflight.multi_agent_vec_env import ScenarioSummary

    from experiments.evaluation import _digest
    from sb3_safedqn.evaluation import EpisodeRecords

    path = os.path.join(results, "cache", "multi_agent", f"{key}.json")
    digest = None if checkpoint is None else _digest(checkpoint)
    if os.path.exists(path):
        cached = read_json(path)
        if cached["checkpoint_sha256"] == digest:
            summaries = [ScenarioSummary(**{**s, "tags": tuple(s["tags"])}) for s in cached["summaries"]]
            return EpisodeRecords(**cached["records"]), summaries
    records, summaries = play()
    write_json(path, {"checkpoint_sha256": digest, "records": dataclasses.asdict(records),
                      "summaries": [dataclasses.asdict(s) for s in summaries]})  # fmt: skip
    return records, summaries


def attack_beta(model: Any, record: dict[str, Any], target: str) -> float:
    """The strategically-timed attack's beta: the (1 - :data:`ATTACK_FREQUENCY`) quantile of the model's
    clean preferences over :data:`PROBE_STEPS` decisions of the validation scenarios."""
    import freeflight

    from sb3_safedqn.attacks import FGSM, Always, VecAttack

    n_airspaces, base = VALIDATION_AIRSPACES
    venv = freeflight.FreeFlightMultiAgentVecEnv(n_airspaces, TRAIN_AIRCRAFT, **evaluation_env(record))
    probe = VecAttack(venv, model, FGSM(0.0), timing=Always(), target=target)
    probe.seed(base)
    obs, values = probe.reset(), []
    for _ in range(PROBE_STEPS):
        obs, _, _, infos = probe.step(model.predict(obs, deterministic=True)[0])
        values += [float(info["attack"]["preference"]) for info in infos]
    return float(np.quantile(values, 1 - ATTACK_FREQUENCY))


def evaluate_all(
    results: str, n_scenarios: int, seeds: Sequence[int], models: Sequence[str], aircraft: Sequence[int] = SCALING_AIRCRAFT,
    attack: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """Every trained model (each seed) and both baselines on the same paired flights, for each aircraft
    count, clean; and the trained models with one attacked aircraft per scenario at :data:`TRAIN_AIRCRAFT`."""
    from experiments.evaluation import load_checkpoint

    layout = ResultsLayout(results)
    entries: list[dict[str, Any]] = []
    records: dict[tuple[str, int | None, int], Any] = {}
    players: list[tuple[str, int | None, Any, dict[str, Any] | None]] = [
        (name, None, baseline(name), None) for name in BASELINES
    ]
    for model in models:
        for seed in seeds:
            record = read_json(layout.run_record(run_name(model, seed)))
            players.append((model, seed, load_checkpoint(results, record["name"], record["algorithm"]), record))
    for name, seed, player, record in players:
        checkpoint = None if record is None else layout.checkpoint(record["name"], "selected")
        label = name.replace(" ", "-") if seed is None else f"{name}-seed{seed}"
        for n in aircraft:
            flights, summaries = cached_flights(
                results, f"{label}.{n}.{n_scenarios}.clean", checkpoint,
                lambda player=player, record=record, n=n: play_flights(player, evaluation_env(record), n, n_scenarios,
                                                                       TEST_BASE_SEED),
            )  # fmt: skip
            records[(name, seed, n)] = flights
            entry = {"model": name, "seed": seed, "aircraft": n, "attack": None, **flight_metrics(flights, summaries, n)}
            entries.append(entry)
            print(_line(entry), flush=True)
        if attack and record is not None:
            target = ATTACK_TARGETS[name]
            beta = attack_beta(player, record, target)
            spec = {"target": target, "beta": beta, "epsilon": ATTACK_EPSILON, "aircraft": ATTACKED_AIRCRAFT,
                    "nominal_frequency": ATTACK_FREQUENCY}  # fmt: skip
            n = TRAIN_AIRCRAFT
            flights, summaries = cached_flights(
                results, f"{label}.{n}.{n_scenarios}.attack-{target}-{beta:.6g}", checkpoint,
                lambda player=player, record=record, spec=spec: play_flights(
                    player, evaluation_env(record), TRAIN_AIRCRAFT, n_scenarios, TEST_BASE_SEED, spec
                ),
            )  # fmt: skip
            attacked = np.asarray(flights.seeds) % n == ATTACKED_AIRCRAFT
            for group, mask in (("attacked aircraft", attacked), ("other aircraft", ~attacked)):
                entry = {"model": name, "seed": seed, "aircraft": n, "attack": {**spec, "flights": group},
                         **flight_metrics(flights, summaries, n, mask)}  # fmt: skip
                entries.append(entry)
                print(_line(entry), flush=True)
    comparisons = []
    for seed in seeds:
        for n in aircraft:
            if ("SafeDQN-X", seed, n) in records and ("DQN-X", seed, n) in records:
                a, b = records[("SafeDQN-X", seed, n)], records[("DQN-X", seed, n)]
                comparisons.append({"seed": seed, "aircraft": n, "a": "SafeDQN-X", "b": "DQN-X",
                                    "nmac_per_flight": paired_difference(a, b, n, "collision"),
                                    "success_per_flight": paired_difference(a, b, n, "success")})  # fmt: skip
    return {"entries": entries, "comparisons": comparisons}


def _line(entry: dict[str, Any]) -> str:
    group = "" if entry["attack"] is None else f" ({entry['attack']['flights']}, attacked)"
    seed = "" if entry["seed"] is None else f" seed {entry['seed']}"
    return (
        f"{entry['model']}{seed}, {entry['aircraft']} aircraft{group}: NMAC {100 * entry['nmac_per_flight']:.2f}%, "
        f"success {100 * entry['success_per_flight']:.1f}%, conflict {100 * entry['conflict_rate']:.3f}%, "
        f"completed/1000 steps {entry['flights_completed_per_1000_env_steps']:.2f}, largest cluster {entry['largest_cluster']}"
    )


# ----------------------------------------------------------------------------- the report
def _pct(value: float | None, ci: list[float] | None = None, digits: int = 1) -> str:
    if value is None:
        return "-"
    text = f"{100 * value:.{digits}f}%"
    return text if ci is None else f"{text} [{100 * ci[0]:.{digits}f}, {100 * ci[1]:.{digits}f}]"


def write_report(results_dir: str, data: dict[str, Any]) -> None:
    """``results/multi_agent.json`` and ``.md``."""
    write_json(os.path.join(results_dir, "multi_agent.json"), data)
    budget = data["budget"]
    lines = [
        "# Multi-agent FreeFlight: shared SafeDQN-X and DQN-X against the baselines",
        "",
        f"Written by `{data['command']}`. Training: {budget['timesteps']:,} transitions per model (all aircraft "
        f"rows together), seeds {budget['seeds']}, {TRAIN_AIRCRAFT} aircraft, no route traffic, k = 3. "
        f"Evaluation: {budget['scenarios']} paired airspace scenarios per aircraft count (every flight of each), "
        "the env's default reward; intervals are 95% bootstrap intervals resampling scenarios. Trained by "
        f"`{budget['training_command']}`; each model is its run's selected checkpoint (best validation score).",
        "",
        "| run | training wall-clock (s) | selected checkpoint (transitions) | its validation success / NMAC |",
        "|---|---|---|---|",
        *(f"| {r['run']} | {r['seconds']:.0f} | {r['selected_timesteps']:,} | "
          f"{_pct(r['selected_success'])} / {_pct(r['selected_collision'])} |" for r in budget["runs"]),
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
            f"epsilon {ATTACK_EPSILON}, strategically timed (beta: the {1 - ATTACK_FREQUENCY:.2f} quantile of the "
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
    if data["comparisons"]:
        lines += ["", "SafeDQN-X minus DQN-X on the same flights (95% interval over scenarios):", "",
                  "| seed | aircraft | NMAC / flight | success / flight |", "|---|---|---|---|"]  # fmt: skip
        for c in data["comparisons"]:
            nmac, success = c["nmac_per_flight"], c["success_per_flight"]
            lines.append(
                f"| {c['seed']} | {c['aircraft']} | {100 * nmac['difference']:+.2f} pp "
                f"[{100 * nmac['ci'][0]:+.2f}, {100 * nmac['ci'][1]:+.2f}] | {100 * success['difference']:+.1f} pp "
                f"[{100 * success['ci'][0]:+.1f}, {100 * success['ci'][1]:+.1f}] |"
            )
    lines += ["", "Targets (issue 14, shared SafeDQN-X, 10 aircraft):", ""]
    for line in data["targets"]:
        lines.append(f"- {line}")
    with open(os.path.join(results_dir, "multi_agent.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {os.path.join(results_dir, 'multi_agent.json')} and multi_agent.md")


def target_verdicts(data: dict[str, Any], budget: dict[str, Any]) -> list[str]:
    """Each target of the issue, met or not, with the numbers."""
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
        if c["aircraft"] == TRAIN_AIRCRAFT:
            high = c["nmac_per_flight"]["ci"][1]
            verdicts.append(
                f"seed {c['seed']}: safer than DQN-X (NMAC difference's interval below 0): {'met' if high < 0 else 'not met'} "
                f"({100 * c['nmac_per_flight']['difference']:+.2f} pp, interval upper end {100 * high:+.2f} pp)"
            )
    verdicts.append(
        f"protocol: {budget['scenarios']} scenarios (issue: 1000), {len(budget['seeds'])} seed(s) (issue: 2), aircraft "
        f"{list(budget['aircraft'])} (issue: 5, 10, 20), training {budget['timesteps']:,} transitions per model"
    )
    return verdicts


# ----------------------------------------------------------------------------- the figure
def draw_scenario_figure(results: str, seed: int, airspace_seed: int = TEST_BASE_SEED) -> str:
    """One 10-aircraft test scenario flown by shared SafeDQN-X, each trail coloured by the safety value V_g."""
    import matplotlib

    matplotlib.use("Agg")
    import freeflight
    import matplotlib.pyplot as plt
    from freeflight.rendering import draw_flights

    from experiments.evaluation import load_checkpoint

    layout = ResultsLayout(results)
    record = read_json(layout.run_record(run_name("SafeDQN-X", seed)))
    model = load_checkpoint(results, record["name"], record["algorithm"])
    env = freeflight.parallel_env(n_aircraft=TRAIN_AIRCRAFT, **evaluation_env(record))
    obs, _ = env.reset(seed=airspace_seed)
    repeat = env.settings.action_repeat
    values: list[list[float]] = [[] for _ in env.possible_agents]
    while env.agents:
        batch = np.stack([obs[agent] for agent in env.agents])
        explanation = model.explain(batch)
        for agent, value in zip(env.agents, np.atleast_1d(explanation.safety_value).tolist(), strict=True):
            i = env.possible_agents.index(agent)
            values[i] += [value] * (repeat if values[i] else repeat + 1)  # the start, then each env step of the decision
        actions = dict(zip(env.agents, np.atleast_1d(explanation.action).tolist(), strict=True))
        obs, _, _, _, _ = env.step(actions)
    trail_values = [np.asarray(v[: len(t)]) for v, t in zip(values, env.trails, strict=True)]
    figure, axes = plt.subplots(figsize=(6.4, 6))
    draw_flights(axes, env, trail_values, "safety value V_g(x)")
    axes.set_title(f"shared SafeDQN-X, {TRAIN_AIRCRAFT} aircraft, scenario {airspace_seed} (seed {seed})", fontsize=9)
    path = os.path.join(layout.figures, "multi_agent_scenario.png")
    os.makedirs(layout.figures, exist_ok=True)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    print(f"wrote {path}")
    return path


def run_summary(results: str, run: str) -> dict[str, Any]:
    """A finished run's wall-clock and its selected checkpoint's validation point."""
    record = read_json(ResultsLayout(results).run_record(run))
    selected = next(point for point in record["curve"] if point["timesteps"] == record["selected"]["timesteps"])
    return {
        "run": run, "seconds": record["seconds"], "timesteps": record["timesteps"],
        "selected_timesteps": selected["timesteps"], "selected_success": selected["success_rate"],
        "selected_collision": selected["collision_rate"],
    }  # fmt: skip


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.multi_agent", description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=None, help="training transitions per model (the YAML's by default)")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument("--stages", nargs="+", default=["train", "evaluate"], choices=["train", "evaluate"])
    parser.add_argument("--scenarios", type=int, default=TEST_AIRSPACES, help="paired airspace scenarios per aircraft count")
    parser.add_argument("--aircraft", type=int, nargs="+", default=list(SCALING_AIRCRAFT))
    parser.add_argument("--no-attack", action="store_true", help="skip the attack on one aircraft per scenario")
    add_backend_arguments(parser)
    parser.add_argument("--results", default=os.path.join("results", "multi_agent"))
    parser.add_argument("--report", default="results", help="folder of multi_agent.json and .md")
    parser.add_argument("--figures-only", action="store_true")
    args = parser.parse_args(argv)
    from experiments.settings import load_settings

    timesteps = args.timesteps or load_settings("safedqn").n_timesteps
    if args.figures_only:
        draw_scenario_figure(args.results, args.seeds[0])
        return
    specs = training_specs(timesteps, args.seeds, args.models)
    if "train" in args.stages:
        with backend_from_arguments(parser, args) as backend:
            backend.run(specs, args.results, "training")
    if "evaluate" in args.stages:
        data = evaluate_all(args.results, args.scenarios, args.seeds, args.models, args.aircraft, not args.no_attack)
        budget = {
            "timesteps": timesteps, "seeds": list(args.seeds), "scenarios": args.scenarios, "aircraft": list(args.aircraft),
        }  # fmt: skip
        budget["training_command"] = (
            f"python -m experiments.multi_agent --timesteps {timesteps} --seeds {' '.join(map(str, args.seeds))} "
            f"--models {' '.join(args.models)} --stages train"
        )
        budget["runs"] = [run_summary(args.results, run_name(model, seed)) for seed in args.seeds for model in args.models]
        argv_text = " ".join(argv if argv is not None else sys.argv[1:])
        data = {"command": f"python -m experiments.multi_agent {argv_text}".strip(), "budget": budget, **data}
        data["targets"] = target_verdicts(data, budget)
        write_report(args.report, data)
        draw_scenario_figure(args.results, args.seeds[0])


if __name__ == "__main__":
    main()
