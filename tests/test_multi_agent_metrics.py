"""The multi-agent study: its metrics (experiments.analysis.multi_agent_metrics), its jobs, and the attack on one
aircraft per scenario."""

import dataclasses
import os

import freeflight
import numpy as np
import pytest
from freeflight.multi_agent_vec_env import ScenarioSummary
from stable_baselines3 import DQN

from experiments.analysis.multi_agent_metrics import flight_metrics, paired_difference
from experiments.jobs.evaluation import cache_file, evaluate
from experiments.jobs.records import ResultsLayout
from experiments.jobs.specs import AttackSpec, spec_key
from experiments.jobs.vec_envs import aircraft_rows
from experiments.studies.multi_agent import (
    ATTACKED_AIRCRAFT,
    GRADIENT_STEPS,
    VEC_ENV,
    entries_of,
    evaluation_spec,
    flights,
    training_specs,
)
from sb3_safedqn.attacks import FGSM, Always, VecAttack
from sb3_safedqn.evaluation import EpisodeRecords, evaluate_safety


def records_of(seeds, collision, success, env_steps, conflict_steps, truncated=None):
    n = len(seeds)
    return EpisodeRecords(
        seeds=list(seeds),
        collision=list(collision),
        success=list(success),
        truncated=list(truncated or [not (c or s) for c, s in zip(collision, success, strict=True)]),
        env_steps=list(env_steps),
        conflict_steps=list(conflict_steps),
        score=[0.0] * n,
        decisions=[10] * n,
        attacked=[0] * n,
        attack_reported=[False] * n,
    )


def test_flight_metrics_by_hand():
    # Two scenarios of 3 aircraft: airspace seeds 4 (flights 12-14) and 5 (flights 15-17).
    records = records_of(
        seeds=[12, 13, 14, 15, 16, 17],
        collision=[True, True, False, False, False, False],
        success=[False, False, True, True, True, False],
        env_steps=[100, 100, 300, 200, 400, 1000],
        conflict_steps=[10, 10, 0, 5, 0, 5],
    )
    summaries = [ScenarioSummary(4, (0, 1, 2), 300, 2), ScenarioSummary(5, (3, 4, 5), 1000, 1)]
    m = flight_metrics(records, summaries, 3)
    assert m["flights"] == 6 and m["scenarios"] == 2
    assert m["nmac_per_flight"] == pytest.approx(2 / 6) and m["success_per_flight"] == pytest.approx(3 / 6)
    assert m["max_step_per_flight"] == pytest.approx(1 / 6)
    assert m["conflict_rate"] == pytest.approx(30 / 2100)
    assert m["flights_completed_per_1000_env_steps"] == pytest.approx(1000 * 3 / 1300)
    assert m["largest_cluster"] == 2 and m["mean_largest_cluster"] == 1.5
    assert m["mean_steps"] == pytest.approx(300)
    # Scenario-resampled intervals: scenario 4 has NMAC 2/3, scenario 5 none.
    low, high = m["ci"]["nmac_per_flight"]
    assert low == 0.0 and high == pytest.approx(2 / 3)
    # Only the chosen flights count per flight; the scenario measures keep every flight.
    aircraft_0 = np.array([True, False, False, True, False, False])
    chosen = flight_metrics(records, summaries, 3, aircraft_0)
    assert chosen["flights"] == 2 and chosen["nmac_per_flight"] == 0.5 and chosen["success_per_flight"] == 0.5
    assert chosen["flights_completed_per_1000_env_steps"] == m["flights_completed_per_1000_env_steps"]
    with pytest.raises(ValueError, match="summaries"):
        flight_metrics(records, summaries[:1], 3)


def test_paired_difference_resamples_scenarios():
    a = records_of([0, 1, 2, 3], [False, False, False, False], [True] * 4, [1] * 4, [0] * 4)
    b = records_of([0, 1, 2, 3], [True, True, False, False], [False, False, True, True], [1] * 4, [0] * 4)
    d = paired_difference(a, b, 2, "collision")
    assert d["difference"] == -0.5 and d["ci"][0] == -1.0 and d["ci"][1] == 0.0
    with pytest.raises(ValueError, match="same flights"):
        paired_difference(a, records_of([0, 1, 2, 4], [False] * 4, [True] * 4, [1] * 4, [0] * 4), 2)


def test_a_pilots_evaluation_job_plays_every_flight_of_the_plan_and_keeps_the_scenarios(tmp_path):
    spec = dataclasses.replace(
        evaluation_spec("heuristic pilot", None, None, 4, 5),
        env_kwargs={"max_steps": 300, "n_aircraft": 4},
        scenarios=flights(5, 70, 4),
    )
    record = evaluate(spec, str(tmp_path))
    assert record["records"]["seeds"] == list(range(280, 300))
    assert sorted(s["airspace_seed"] for s in record["scenario_summaries"]) == [70, 71, 72, 73, 74]
    records = EpisodeRecords(**record["records"])
    summaries = [ScenarioSummary(**{**s, "tags": tuple(s["tags"])}) for s in record["scenario_summaries"]]
    m = flight_metrics(records, summaries, 4)
    assert m["flights"] == 20 and 0 <= m["nmac_per_flight"] <= 1 and m["largest_cluster"] >= 1
    # A pilot needs no checkpoint: its evaluation is cached by its spec, and read back as it was written.
    assert os.path.exists(cache_file(spec, str(tmp_path))) and not os.path.exists(
        ResultsLayout(str(tmp_path)).checkpoint(spec.run, "selected")
    )
    assert evaluate(spec, str(tmp_path))["records"] == record["records"]
    assert spec_key(dataclasses.replace(spec, pilot={"k_neighbors": 1})) != spec_key(spec)
    entries = entries_of([{**record, "model": "heuristic pilot", "seed": None, "aircraft": 4}], [], [], [4])
    assert [e["model"] for e in entries["entries"]] == ["heuristic pilot"] and entries["comparisons"] == []


def test_one_compromised_aircraft_per_scenario():
    assert AttackSpec(0.05, "always", "total", aircraft=ATTACKED_AIRCRAFT).aircraft == 0
    with pytest.raises(ValueError, match="AttackSpec.aircraft"):
        AttackSpec(0.05, "always", "total", aircraft=-1)
    n = 4
    venv = freeflight.FreeFlightMultiAgentVecEnv(3, n, max_steps=200)
    model = DQN("MlpPolicy", venv, buffer_size=10, seed=0)
    attack = VecAttack(venv, model, FGSM(0.05), Always(), indices=np.arange(3) * n + ATTACKED_AIRCRAFT)
    metrics = evaluate_safety(model, attack, scenarios=freeflight.multi_agent_flights(6, n, base_seed=3), n_bootstrap=0)
    attacked = np.asarray(metrics.records.attacked)
    is_target = np.asarray(metrics.records.seeds) % n == ATTACKED_AIRCRAFT
    assert (attacked[is_target] == np.asarray(metrics.records.decisions)[is_target]).all()  # always, on its row
    assert (attacked[~is_target] == 0).all()


def test_training_specs_share_one_model_over_every_aircraft():
    specs = training_specs(400_000, seeds=[0], models=["SafeDQN-X", "DQN-X"])
    safe, dqn = specs
    assert [s.name for s in specs] == ["MA-SafeDQN-X-seed0", "MA-DQN-X-seed0"]
    assert safe.n_envs == dqn.n_envs == 40 and safe.vec_env == VEC_ENV == "experiments.multi_agent:aircraft_rows"
    assert safe.hyperparameters["safety_threshold"] == "mean" and "safety_threshold" not in dqn.hyperparameters
    assert safe.hyperparameters["gradient_steps"] == GRADIENT_STEPS == 5  # one update per 8 transitions, as the YAML
    assert safe.env_kwargs["n_aircraft"] == 10 and safe.env_kwargs["n_routes"] == 0
    venv = aircraft_rows(40, **safe.env_kwargs)
    assert venv.num_envs == 40 and venv.n_scenarios == 4
    with pytest.raises(ValueError, match="multiple of n_aircraft"):
        aircraft_rows(45, n_aircraft=10)


def test_the_scenario_figure_is_drawn_from_the_saved_flight_alone(tmp_path):
    from experiments.figures.multi_agent import figure_scenario
    from experiments.jobs.flights import scenario_flight
    from experiments.jobs.records import read_json, write_json
    from experiments.studies.multi_agent import evaluation_env
    from sb3_safedqn import SafeDQN

    committed = os.path.join(os.path.dirname(__file__), "..", "results", "multi_agent")
    record = read_json(os.path.join(committed, "runs", "MA-SafeDQN-X-seed0.json"))
    model = SafeDQN.load(os.path.join(committed, "checkpoints", "MA-SafeDQN-X-seed0.selected.zip"), device="cpu")
    flight = scenario_flight(model, {**evaluation_env(record), "max_steps": 100}, 3, 100_000)
    assert len(flight["trail_values"]) == 3 and all(len(values) > 1 for values in flight["trail_values"])
    write_json(str(tmp_path / "flight.json"), flight)
    first = figure_scenario(read_json(str(tmp_path / "flight.json")), str(tmp_path / "a"), "title")
    second = figure_scenario(flight, str(tmp_path / "b"), "title")
    with open(first, "rb") as a, open(second, "rb") as b:
        assert a.read() == b.read()  # the saved flight replays to the same picture


def test_the_multi_agent_claims_are_marked_by_the_exact_test_of_the_per_seed_nmac(tmp_path):
    from experiments.analysis.multi_agent_metrics import cross_seed
    from experiments.jobs.records import write_json
    from experiments.studies.analysis import mark, multi_agent_evidence

    def entries(seeds: int) -> list[dict]:
        rates = {"SafeDQN-X": 0.01, "DQN-X-dueling": 0.04, "DQN-X": 0.05}
        return [
            {"model": model, "seed": seed, "aircraft": 10, "attack": None, "nmac_per_flight": rate + 0.001 * seed,
             "success_per_flight": 0.9, "max_step_per_flight": 0.05}
            for model, rate in rates.items()
            for seed in range(seeds)
        ]  # fmt: skip

    pairs = [("SafeDQN-X", "DQN-X-dueling"), ("SafeDQN-X", "DQN-X")]
    for seeds, expected in ((3, "not testable"), (5, "reproduced")):
        write_json(
            str(tmp_path / "multi_agent.json"),
            {"budget": {"timesteps": 400_000}, "cross_seed": cross_seed(entries(seeds), pairs, 50)},
        )
        claims = multi_agent_evidence(str(tmp_path))
        assert all(len(evidence) == 1 and mark(evidence) == expected for evidence in claims.values()), (seeds, claims)
    (control,) = claims[next(c for c in claims if "dueling" in c)]
    assert control.better_value == pytest.approx(0.012) and control.worse_value == pytest.approx(0.042)
    assert control.smallest_p == pytest.approx(1 / 252) and control.p_better == pytest.approx(1 / 252)
