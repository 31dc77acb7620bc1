"""The experiments: specs, the YAML settings, training with resume, the runner, the studies, their reports and figures."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import inspect
import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from experiments import command
from experiments.analysis import table1
from experiments.analysis.comparison import compare_evaluations
from experiments.analysis.robustness import px
from experiments.jobs.records import ResultsLayout, read_json, record_algorithm, write_json
from experiments.jobs.runner import JobsFailed, LocalBackend
from experiments.jobs.schedules import ExponentialSchedule, build_learning_rate
from experiments.jobs.settings import REWARD_PARAMETERS, evaluation_env_kwargs, load_settings, parse_kwargs_string
from experiments.jobs.specs import (
    AttackSpec,
    EvalSpec,
    ScenarioSet,
    TrainSpec,
    evaluation_of,
    spec_from_dict,
    spec_key,
    spec_to_dict,
    training_spec,
)
from experiments.jobs.training import train
from experiments.studies import STUDIES, common, paper
from experiments.studies.study import run
from tests.callbacks import Interrupt, InterruptAfter

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "results"
TINY = {"learning_starts": 64, "buffer_size": 2000, "batch_size": 16}
TINY_BUDGET = common.Budget(
    "tiny", 256, (0,), 128, 256, 128, 4, table_scenarios=4, validation_scenarios=4, hyperparameters=TINY
)


def study_args(name: str, *argv: str, **fields):
    """A study's options as its command line parses them, with ``fields`` set after (a tiny budget)."""
    _, args = command.parse(STUDIES[name], list(argv), f"python -m experiments {name}")
    for key, value in fields.items():
        setattr(args, key, value)
    return args


@pytest.fixture(autouse=True)
def one_torch_thread():
    """As every job runs (experiments.runner.execute): one torch thread, so that the 2 cores are not oversubscribed."""
    import torch as th

    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def tiny_spec(name: str = "SafeDQN-X-seed0", timesteps: int = 512, **overrides) -> TrainSpec:
    spec = training_spec(
        name,
        "SafeDQN",
        timesteps,
        0,
        ScenarioSet(4, 10, 300_000),
        128,
        env_kwargs=common.X_ENV,
        hyperparameters={**common.PAPER_RULE, **TINY},
        tags={"model": "SafeDQN-X", "k": None},
    )
    return dataclasses.replace(spec, **overrides)


# ----------------------------------------------------------------------------- specs
def test_specs_round_trip_through_json_and_pickle():
    train_spec = common.training_specs(common.budgets()["default"], ["SafeDQN-X"])[0]
    attack = AttackSpec(0.03, "st", "safety", 0.005)
    eval_spec = EvalSpec(
        "SafeDQN-X-seed0",
        "SafeDQN",
        {"n_routes": 10, "observation": "knn"},
        ScenarioSet(20, 10, 1),
        attack=attack,
        probe_steps=3,
        tags={"model": "SafeDQN-X", "routes": (5, 10)},
    )
    for spec in (train_spec, eval_spec):
        data = json.loads(json.dumps(spec_to_dict(spec)))
        assert spec_from_dict(data) == spec
        assert pickle.loads(pickle.dumps(spec)) == spec
    assert eval_spec.tags["routes"] == [5, 10]  # stored as JSON reads it back, so that the round trip is equal
    # The key names what is computed: tags do not change it, a setting does.
    assert spec_key(train_spec) == spec_key(dataclasses.replace(train_spec, tags={"other": 1}))
    assert spec_key(train_spec) != spec_key(dataclasses.replace(train_spec, seed=5))


def test_specs_refuse_bad_input_with_clear_errors():
    spec = tiny_spec()
    with pytest.raises(ValueError, match="multiple of n_envs"):
        dataclasses.replace(spec, eval_every=100)
    with pytest.raises(ValueError, match="divide timesteps"):
        dataclasses.replace(spec, timesteps=128 * 3 + 16)
    with pytest.raises(ValueError, match="file-name-safe"):
        dataclasses.replace(spec, name="../x")
    with pytest.raises(ValueError, match="learning_rate"):
        dataclasses.replace(spec, hyperparameters={"learning_rate": "cosine"})
    with pytest.raises(TypeError, match="JSON data"):
        dataclasses.replace(spec, tags={"f": len})
    with pytest.raises(ValueError, match="algorithm must be one of"):
        dataclasses.replace(spec, algorithm="sb3_safedqn.SafeDQN")
    with pytest.raises(ValueError, match="vec_env must be one of"):
        dataclasses.replace(spec, vec_env="gym")
    with pytest.raises(ValueError, match="timing"):
        AttackSpec(0.03, "sometimes", "safety")
    with pytest.raises(ValueError, match="needs a value"):
        AttackSpec(0.03, "uniform", "safety")
    with pytest.raises(ValueError, match="spec kind"):
        spec_from_dict({"kind": "dance"})
    with pytest.raises(ValueError, match="no fields"):
        spec_from_dict({**spec_to_dict(spec), "colour": "red"})


# ----------------------------------------------------------------------------- settings
def test_the_yaml_is_the_single_source_of_the_training_settings():
    settings = load_settings("safedqn")
    assert dataclasses.replace(load_settings("DQN"), algorithm="safedqn") == settings  # DQN and SafeDQN: one entry
    assert settings.n_envs == 16 and settings.policy == "MlpPolicy"
    assert settings.hyperparameters["policy_kwargs"] == {"net_arch": [128, 64, 32]}
    # The demo reads the same settings...
    path = ROOT / "examples" / "train_safedqn_freeflight.py"
    module_spec = importlib.util.spec_from_file_location("demo_under_test", path)
    demo = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(demo)  # defines main() and SETTINGS; trains nothing
    assert settings == demo.SETTINGS
    # ... as the experiments do: every Table 1 model trains with the YAML's values, plus only its own.
    for spec in common.training_specs(common.budgets()["default"]):
        model = common.MODELS[spec.tags["model"]]
        assert spec.hyperparameters == {**settings.hyperparameters, **model.hyperparameters}
        k = {} if spec.tags["k"] is None else {"k_neighbors": spec.tags["k"]}
        assert spec.env_kwargs == {**settings.env_kwargs, **model.env_kwargs, **k}
        assert spec.n_envs == settings.n_envs and spec.policy == settings.policy
    assert common.budgets()["default"].timesteps == settings.n_timesteps


def test_evaluation_settings_are_derived_from_the_training_ones():
    from freeflight import FreeFlightEnv

    assert set(REWARD_PARAMETERS) <= set(inspect.signature(FreeFlightEnv).parameters)
    settings = load_settings("safedqn")
    assert settings.eval_env_kwargs == {"relative_positions": True}
    assert evaluation_env_kwargs({"n_routes": 5, "progress_reward": 1.0, "step_penalty": -1.0}) == {"n_routes": 5}


def test_settings_loader_refuses_what_it_cannot_apply(tmp_path):
    file = tmp_path / "algo.yml"
    file.write_text("env-a:\n  n_timesteps: 10\n  policy: MlpPolicy\n  env_wrapper: gymnasium.wrappers.TimeLimit\n")
    with pytest.raises(ValueError, match="env_wrapper"):
        load_settings(path=file, env_id="env-a")
    with pytest.raises(ValueError, match="no entry for env"):
        load_settings(path=file, env_id="env-b")
    with pytest.raises(ValueError, match="no hyperparameter file"):
        load_settings("nosuchalgo")
    assert parse_kwargs_string("dict(net_arch=[64], residual=True)") == {"net_arch": [64], "residual": True}
    with pytest.raises(ValueError, match="literal"):
        parse_kwargs_string("dict(activation_fn=nn.Tanh)")


def test_learning_rate_schedules():
    schedule = build_learning_rate({"schedule": "exponential", "initial": 1e-4, "decay": 0.9, "every": 100}, 1000)
    assert isinstance(schedule, ExponentialSchedule)
    assert schedule(1.0) == pytest.approx(1e-4)
    assert schedule(1 - 250 / 1000) == pytest.approx(1e-4 * 0.9**2)
    assert build_learning_rate("lin_0.001", 1000)(0.5) == pytest.approx(0.0005)
    assert build_learning_rate(3e-4, 1000) == 3e-4
    with pytest.raises(ValueError, match="decay"):
        build_learning_rate({"schedule": "exponential", "initial": 1e-4, "decay": 1.5, "every": 1}, 10)


# ----------------------------------------------------------------------------- aggregation
def test_paper_scale_rescoring_matches_the_env_with_that_penalty():
    from freeflight import FreeFlightEnv

    measured, paper_scale = FreeFlightEnv(), FreeFlightEnv(conflict_penalty=-0.1)
    rng = np.random.default_rng(0)
    scores, conflicts, collisions, truth = [], [], [], []
    for seed in range(40):
        actions = rng.integers(0, 9, size=200)
        episode = []
        for env in (measured, paper_scale):
            env.reset(seed=seed, options={"n_routes": 25})
            score = conflict_steps = 0.0
            for action in actions:
                _, reward, terminated, truncated, info = env.step(int(action))
                score += reward
                conflict_steps += info["conflict_steps"]
                if terminated or truncated:
                    break
            episode.append((score, conflict_steps, info["is_collision"]))
        (score, conflict_steps, collided), (true_score, _, _) = episode
        scores.append(score), conflicts.append(conflict_steps), collisions.append(collided), truth.append(true_score)
    assert any(collisions) and sum(conflicts) > sum(collisions)  # both kinds of safety event occurred
    rescored = table1.rescored(np.array(scores), np.array(conflicts), np.array(collisions), -0.1, measured.conflict_penalty)
    np.testing.assert_allclose(rescored, truth, atol=1e-9)


# ----------------------------------------------------------------------------- training, resume, the runner
class RecordStart(BaseCallback):
    def _on_training_start(self) -> None:
        self.start = (self.model.num_timesteps, self.model.replay_buffer.size(), self.model.exploration_rate)

    def _on_step(self) -> bool:
        return True


def test_an_interrupted_run_continues_from_its_checkpoint_on_the_same_schedule(tmp_path):
    spec = tiny_spec()
    whole = train(spec, str(tmp_path / "whole"))
    with pytest.raises(Interrupt):
        train(spec, str(tmp_path / "cut"), callback=InterruptAfter(256))
    work = ResultsLayout(str(tmp_path / "cut")).work_dir(spec.name)
    assert read_json(os.path.join(work, "state.json"))["timesteps"] == 256
    assert not os.path.exists(ResultsLayout(str(tmp_path / "cut")).run_record(spec.name))
    start = RecordStart()
    resumed = train(spec, str(tmp_path / "cut"), callback=start)
    # It continued from the checkpoint at 256 transitions, with its replay buffer (16 rows of 16 envs).
    assert start.start[:2] == (256, 256 // spec.n_envs)
    assert [p["timesteps"] for p in resumed["curve"]] == [p["timesteps"] for p in whole["curve"]] == [128, 256, 384, 512]
    # The same seed gave the same run up to the interruption (compared as JSON: NaN is a value there).
    assert json.dumps(resumed["curve"][:2]) == json.dumps(whole["curve"][:2])
    assert resumed["timesteps"] == whole["timesteps"] == 512
    assert resumed["selected"] == aggregate_selected(resumed["curve"])
    from sb3_safedqn import SafeDQN

    last = [SafeDQN.load(ResultsLayout(str(tmp_path / d)).checkpoint(spec.name, "last")) for d in ("whole", "cut")]
    assert last[0].exploration_rate == last[1].exploration_rate  # the exploration schedule ran on, not restarted
    # and so did the count of steps (target updates) and of gradient steps: the checkpoint held the whole step.
    assert (last[0]._n_calls, last[0]._n_updates) == (last[1]._n_calls, last[1]._n_updates) == (32, 2 * (32 - 4))
    assert not os.path.exists(work)  # finished: the working folder (replay buffers) is gone
    # A finished run is skipped: train returns its record and trains nothing.
    assert json.dumps(train(spec, str(tmp_path / "cut"), callback=InterruptAfter(0))) == json.dumps(resumed)
    # A record of this name from other settings is not silently reused.
    with pytest.raises(ValueError, match="other settings"):
        train(dataclasses.replace(spec, seed=1), str(tmp_path / "cut"))


def aggregate_selected(curve):
    best = max(curve, key=lambda p: p["mean_score"])
    first = next(p for p in curve if p["mean_score"] == best["mean_score"])
    return {"timesteps": first["timesteps"], "mean_score": first["mean_score"]}


def reproduce(results: str, backend) -> list[str]:
    """The paper study's Table 1 on the tiny budget, DQN-X and SafeDQN-X only."""
    args = study_args(
        "paper",
        "--results",
        results,
        "--stages",
        "train,evaluate,table",
        "--parts",
        "table1",
        budget=TINY_BUDGET,
        models=["DQN-X", "SafeDQN-X"],
        k_curves=False,
    )
    return run(STUDIES["paper"], args, backend)


def test_pipeline_end_to_end_on_the_local_backend(tmp_path):
    results = str(tmp_path)
    with LocalBackend(processes=2, progress=False) as backend:
        written = reproduce(results, backend)
    layout = ResultsLayout(results)
    assert written == [layout.output("table1.json"), layout.output("table1.md")]
    runs = {r["name"]: r for r in layout.run_records()}
    assert sorted(runs) == ["DQN-X-seed0", "SafeDQN-X-seed0"]
    for name, run_record in runs.items():
        assert [p["timesteps"] for p in run_record["curve"]] == [128, 256]
        assert os.path.exists(layout.checkpoint(name, "selected")) and os.path.exists(layout.checkpoint(name, "last"))
        assert record_algorithm(run_record) == spec_from_dict(run_record["spec"]).algorithm
    assert runs["SafeDQN-X-seed0"]["hyperparameters"]["safety_threshold"] == "mean"
    rows = read_json(layout.output("table1.json"))
    assert [(r["model"], r["routes"]) for r in rows] == [("DQN-X", 5), ("SafeDQN-X", 5), ("DQN-X", 10), ("SafeDQN-X", 10)]
    assert all(r["episodes"] == 4 and r["seeds"] == [0] for r in rows)
    assert "| SafeDQN-X10 |" in Path(layout.output("table1.md")).read_text()
    # Run again: everything is skipped (training records and evaluation caches), with the same outputs.
    mtimes = {name: os.path.getmtime(layout.run_record(name)) for name in runs}
    with LocalBackend(processes=1, progress=False) as backend:
        reproduce(results, backend)
    assert {name: os.path.getmtime(layout.run_record(name)) for name in runs} == mtimes
    assert json.dumps(read_json(layout.output("table1.json"))) == json.dumps(rows)
    assert all(r["training_episodes"] == runs[f"{r['model']}-seed0"]["training_episodes"] for r in rows)
    # Table 1 of two budgets: another folder's rows merged in, each row and paragraph naming its budget.
    both, other = tmp_path / "both", tmp_path / "other"
    for folder, budget in ((both, "default"), (other, "paper")):
        folder.mkdir()
        write_json(str(folder / "table1.json"), [{**row, "budget": budget} for row in rows])
    command.main(["paper", "--tables-only", "--results", str(both), "--include", str(other)])
    merged = read_json(str(both / "table1.json"))
    assert [(r["budget"], r["model"], r["routes"]) for r in merged] == [
        (budget, r["model"], r["routes"]) for r in rows for budget in ("default", "paper")
    ]
    text = (both / "table1.md").read_text()
    assert "Budget `default`: 800,000" in text and "Budget `paper`: 1,600,000" in text
    assert "| SafeDQN-X10 | default, 1 seed |" in text and "| SafeDQN-X10 | paper, 1 seed |" in text
    # Merging again replaces the other budget's rows rather than adding them twice.
    command.main(["paper", "--tables-only", "--results", str(both), "--include", str(other)])
    assert read_json(str(both / "table1.json")) == merged
    write_json(str(other / "table1.json"), [{**rows[0], "budget": "huge"}])
    with pytest.raises(ValueError, match="unknown budgets \\['huge'\\]"):
        command.main(["paper", "--tables-only", "--results", str(both), "--include", str(other)])
    # A comparison under attack meets every model with every target it has, and keeps the strongest.
    command.main(
        [
            "comparison",
            "--results",
            results,
            "--models",
            "DQN-X",
            "SafeDQN-X",
            "--baseline",
            "DQN-X",
            "--attack-epsilon",
            "0.05",
            "--scenarios",
            "4",
            "--name",
            "attacked",
            "--processes",
            "1",
        ]
    )
    output = read_json(layout.output("attacked.json"))
    last = [e for e in output["evaluations"] if e["checkpoint"] == "last"]
    targets = sorted((e["model"], e["target"]) for e in last)
    assert targets == [("DQN-X", "total"), ("SafeDQN-X", "goal"), ("SafeDQN-X", "safety"), ("SafeDQN-X", "total")]
    strongest = output["strongest_target"]["SafeDQN-X"]["last"]
    collisions = {e["target"]: e["metrics"]["collision_rate"] for e in last if e["model"] == "SafeDQN-X"}
    assert collisions[strongest] == max(collisions.values())
    assert output["comparisons"]["last"]["models"]["SafeDQN-X"]["pooled"]["collision_rate"] == collisions[strongest]
    assert "Regenerate with `python -m experiments.comparison --results" in Path(layout.output("attacked.md")).read_text()
    # A model whose runs another study named: its evaluations carry the model's label (and are the cached ones).
    chosen = common.comparison_runs(layout.run_records(), ["DQN-X", "Renamed"], run_stems={"Renamed": "SafeDQN-X"})
    with LocalBackend(processes=1, progress=False) as backend:
        evaluations = backend.run(
            common.comparison_specs(chosen, ["DQN-X", "Renamed"], ScenarioSet(4, 10, 200_000), ("last",)), results
        )
    aliased = compare_evaluations(evaluations, ["DQN-X", "Renamed"], "DQN-X", ("last",), pairs=[("Renamed", "DQN-X")])
    assert sorted({(e["model"], e["name"]) for e in aliased["evaluations"]}) == [
        ("DQN-X", "DQN-X-seed0"),
        ("Renamed", "SafeDQN-X-seed0"),
    ]
    assert {(i["model"], i["baseline"]) for i in aliased["comparisons"]["last"]["improvements"]} == {("Renamed", "DQN-X")}


def test_a_failed_job_is_reported_with_its_spec_and_traceback_and_the_others_finish(tmp_path):
    spec = tiny_spec(timesteps=128)
    missing = EvalSpec("Nobody-seed0", "DQN", {"n_routes": 10}, ScenarioSet(2, 10, 0))
    with LocalBackend(processes=1, progress=False) as backend, pytest.raises(JobsFailed) as failed:
        backend.run([missing, spec], str(tmp_path))
    assert len(failed.value.failures) == 1 and "Nobody-seed0" in str(failed.value) and "FileNotFoundError" in str(failed.value)
    assert os.path.exists(ResultsLayout(str(tmp_path)).run_record(spec.name))


def test_a_study_varies_the_algorithm_settings_env_and_evaluated_checkpoint(tmp_path):
    from stable_baselines3 import DQN

    from sb3_safedqn import SafeDQN

    paper_env = {**common.X_ENV, "relative_positions": False, "progress_reward": 0.0, "conflict_penalty": -0.5}
    decay = {"schedule": "exponential", "initial": 1e-4, "decay": 0.5, "every": 128}
    overrides = {**TINY, "safety_threshold": "median", "learning_rate": decay, "policy_kwargs": {"residual": True}}
    validation = ScenarioSet(2, 10, 300_000)
    specs = [
        training_spec(
            "SafeDQN-X-paper-seed3", "SafeDQN", 256, 3, validation, 128, env_kwargs=paper_env, hyperparameters=overrides
        ),
        training_spec(
            "DQN-X-seed3",
            "stable_baselines3:DQN",
            256,
            3,
            validation,
            128,
            env_kwargs=common.X_ENV,
            hyperparameters=TINY,
            settings_algorithm="dqn",
        ),
    ]
    with LocalBackend(processes=1, progress=False) as backend:
        runs = backend.run(specs, str(tmp_path))
        tests = [evaluation_of(run, 10, ScenarioSet(2, 10, 0), checkpoint=c) for run in runs for c in ("selected", "last")]
        evaluations = backend.run(tests, str(tmp_path))
    layout = ResultsLayout(str(tmp_path))
    safe = SafeDQN.load(layout.checkpoint("SafeDQN-X-paper-seed3", "last"))
    assert safe.safety_threshold == "median" and safe.policy.residual and safe.policy.net_arch == [128, 64, 32]
    assert safe.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4 * 0.5**2)  # decayed at 128 and 256
    assert not safe.observation_space.low.min() < 0  # absolute positions: no negative features
    assert isinstance(DQN.load(layout.checkpoint("DQN-X-seed3", "selected")), DQN)
    assert [(e["name"], e["checkpoint"]) for e in evaluations] == [(t.run, t.checkpoint) for t in tests]
    assert tests[0].env_kwargs == {"n_routes": 10, "observation": "knn", "k_neighbors": 3, "relative_positions": False}


# ----------------------------------------------------------------------------- the first run records
def test_the_first_run_records_without_a_spec_are_read_and_skipped_not_retrained(tmp_path):
    os.makedirs(tmp_path / "runs")
    shutil.copy(COMMITTED / "runs" / "DQN-X-seed0.json", tmp_path / "runs")
    first = read_json(str(tmp_path / "runs" / "DQN-X-seed0.json"))
    assert "spec" not in first and record_algorithm(first) == "DQN"
    spec = next(s for s in common.training_specs(common.budgets()["default"], ["DQN-X"]) if s.name == "DQN-X-seed0")
    assert json.dumps(train(spec, str(tmp_path), callback=InterruptAfter(0))) == json.dumps(first)
    evaluation = evaluation_of(first, 10, ScenarioSet(2, 10, 0))
    assert evaluation.env_kwargs == {"n_routes": 10, "observation": "knn", "relative_positions": True, "k_neighbors": 3}


# ----------------------------------------------------------------------------- figures
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_heat_maps_data_is_what_the_checkpoint_gives_to_the_precision_stored(tmp_path):
    """The heat maps' numbers come from the SafeDQN-X checkpoint: rerun, they match the committed file up to
    the last stored digit (the network's float results differ in their last bits between CPUs)."""
    from experiments.jobs import heatmaps

    os.makedirs(tmp_path / "runs")
    os.makedirs(tmp_path / "checkpoints")
    shutil.copy(COMMITTED / "runs" / "SafeDQN-X-seed0.json", tmp_path / "runs")
    shutil.copy(COMMITTED / "checkpoints" / "SafeDQN-X-seed0.selected.zip", tmp_path / "checkpoints")
    fresh, committed = heatmaps.heatmap_states(str(tmp_path)), read_json(str(COMMITTED / "heatmaps.json"))
    assert fresh is not None and fresh.keys() == committed.keys()
    assert {k: v for k, v in fresh.items() if k != "states"} == {k: v for k, v in committed.items() if k != "states"}
    for new, old in zip(fresh["states"], committed["states"], strict=True):
        assert (new["label"], new["seed"], new["actions"]) == (old["label"], old["seed"], old["actions"])
        for key, value in old.items():
            if isinstance(value, float) or (isinstance(value, list) and isinstance(value[0], float)):
                np.testing.assert_allclose(new[key], value, atol=2 * 10.0**-heatmaps.DECIMALS, err_msg=key)
            else:
                assert new[key] == value, key
    assert heatmaps.heatmap_states(str(tmp_path / "runs")) is None  # no checkpoint: no heat maps


def _synthetic_evaluation(name: str, seed: int, collisions: int, episodes: int = 20) -> dict:
    """An evaluation record as the runner returns it, with ``collisions`` crashes in ``episodes`` episodes."""
    from sb3_safedqn.evaluation import EpisodeRecords, summarize

    records = EpisodeRecords()
    for episode in range(episodes):
        crashed = episode < collisions
        records.seeds.append(episode)
        records.collision.append(crashed)
        records.success.append(not crashed)
        records.truncated.append(False)
        records.env_steps.append(100 + episode)
        records.conflict_steps.append(int(crashed))
        records.score.append(-1.0 if crashed else 1.0)
        records.decisions.append(10)
        records.attacked.append(0)
        records.attack_reported.append(False)
    return {"name": name, "seed": seed, "metrics": summarize(records).as_dict(), "records": dataclasses.asdict(records)}


def test_a_comparison_pools_the_episodes_of_all_seeds_and_ranks_the_models_across_seeds():
    from experiments.analysis import comparison

    groups = {
        "safe": [_synthetic_evaluation(f"safe-seed{s}", s, collisions=1) for s in range(3)],
        "base": [_synthetic_evaluation(f"base-seed{s}", s, collisions=4 + s) for s in range(3)],
    }
    result = comparison.compare(groups, [("safe", "base")], reps=200)
    assert result["models"]["safe"]["pooled"]["collision_rate"] == pytest.approx(3 / 60)
    assert result["models"]["base"]["pooled"]["collision_rate"] == pytest.approx((4 + 5 + 6) / 60)
    assert result["models"]["base"]["per_seed"]["collision_rate"] == pytest.approx([0.2, 0.25, 0.3])
    collisions = next(item for item in result["improvements"] if item["metric"] == "collision_rate")
    # Fewer collisions on every seed: the safe model is better in every pair of runs, but 3 seeds against 3
    # cannot reach p < 0.05 in the exact test (the smallest two-sided p is 2/20), whatever the interval says.
    assert collisions["probability"] == pytest.approx(1.0) and not collisions["significant"]
    assert collisions["p_two_sided"] == pytest.approx(0.1) and not collisions["testable"]
    table = comparison.markdown_table(result, "synthetic")
    assert "| safe | 3 | 5.0% [" in table
    assert "| safe | base | collision_rate | 1.00 | [1.00, 1.00] | 0.1 | not testable at 5% (3 vs 3 seeds) |" in table
    five = {
        "safe": [_synthetic_evaluation(f"safe-seed{s}", s, collisions=1) for s in range(5)],
        "base": [_synthetic_evaluation(f"base-seed{s}", s, collisions=4 + s) for s in range(5)],
    }
    five_table = comparison.markdown_table(comparison.compare(five, [("safe", "base")], reps=50))
    assert "| safe | base | collision_rate | 1.00 | [1.00, 1.00] | 0.00794 | yes |" in five_table
    one_seed = comparison.compare({name: runs[:1] for name, runs in groups.items()}, [("safe", "base")], reps=50)
    assert not any(item["significant"] for item in one_seed["improvements"])
    one_seed_table = comparison.markdown_table(one_seed)
    assert "| safe | base | collision_rate | 1.00 | [1.00, 1.00] | 1 | not testable at 5% (1 vs 1 seeds) |" in one_seed_table
    with pytest.raises(ValueError, match="kept no episodes"):
        comparison.pooled_metrics([{"name": "x", "metrics": {}}])


def test_the_threshold_study_shares_the_paper_studys_mean_and_dqn_runs():
    from experiments.studies import threshold_rules

    specs = threshold_rules.study_specs([0], ["mean", "mean-margin:5%"])
    names = [spec.name for spec in specs]
    assert names == [
        "DQN-X-seed0",
        "SafeDQN-X-seed0",
        "SafeDQN-X-meanmargin5pct-seed0",
        "DQN-10-seed0",
        "SafeDQN-10-seed0",
        "SafeDQN-10-meanmargin5pct-seed0",
    ]
    paper_specs = {spec.name: spec for spec in common.training_specs(common.budgets()["default"], k_curves=False)}
    by_name = {spec.name: spec for spec in specs}
    # The mean-rule and DQN runs are the paper study's, so their finished runs are reused.
    for name in ("DQN-X-seed0", "SafeDQN-X-seed0", "DQN-10-seed0", "SafeDQN-10-seed0"):
        assert by_name[name].hyperparameters == paper_specs[name].hyperparameters
    margin = by_name["SafeDQN-X-meanmargin5pct-seed0"]
    assert margin.hyperparameters == {**paper_specs["SafeDQN-X-seed0"].hyperparameters, "safety_threshold": "mean-margin:5%"}
    assert threshold_rules.rule_tag("margin:0.05") == "margin0p05"
    # The Markdown names the command that regenerates it: these seeds and rules, not the defaults.
    text = threshold_rules.markdown({"scenarios": dataclasses.asdict(common.TEST_SCENARIOS), "comparisons": {}}, specs)
    assert "`python -m experiments.threshold_rules --seeds 0 --rules mean mean-margin:5%`" in text


def test_path_length_takes_the_env_steps_apart_into_path_and_speed():
    import freeflight
    from freeflight.pilots import HeuristicPilot

    from experiments.jobs.paths import fly
    from experiments.studies import path_length

    episodes = fly(HeuristicPilot(), {"n_routes": 10}, freeflight.paired_scenarios(3, 10, 200_000))
    summary = path_length.summarize(episodes)
    assert summary["episodes"] == 3 and summary["success_rate"] > 0
    for e in (e for e in episodes if e["success"]):
        assert e["steps"] * e["mean_speed"] == pytest.approx(e["path"])
        # Reaching the goal circle takes at least the straight distance to it, within one env step's flight.
        assert e["path"] >= e["straight"] - freeflight.scenario.MAX_SPEED
        assert e["detour"] == pytest.approx(e["path"] / e["straight"])
        assert 0 <= e["near_goal_path"] <= e["path"] and 0 <= e["turn_fraction"] <= 1
    assert "| heuristic pilot |" in path_length.markdown(
        {
            "scenarios": 3,
            "routes": 10,
            "base_seed": 200_000,
            "action_repeat": 5,
            "rows": [{"source": "heuristic pilot", "model": "heuristic pilot", "seed": None, "timesteps": None, **summary}],
        }
    )


# ----------------------------------------------------------------------------- robustness
def test_a_robust_spec_round_trips_and_trains_a_model_with_its_robust_config(tmp_path):
    from experiments.jobs.defences import build_robust
    from sb3_safedqn import SafeDQN
    from sb3_safedqn.attacks import PGD
    from sb3_safedqn.robust import AdversarialTraining, SARegularizer

    robust = {
        "defence": "adversarial",
        "epsilon": 0.05,
        "perturbation": "pgd",
        "steps": 3,
        "probability": 0.25,
        "target": "safety",
        "epsilon_schedule": [0.0, 0.5],
    }
    spec = tiny_spec("SafeDQN-X-adv-seed0", 256, hyperparameters={**tiny_spec().hyperparameters, "robust": robust})
    assert spec_from_dict(json.loads(json.dumps(spec_to_dict(spec)))) == spec
    expected = AdversarialTraining(PGD(0.05, steps=3), probability=0.25, target="safety", epsilon_schedule=(0.0, 0.5))
    assert build_robust(robust) == expected
    assert build_robust({"defence": "sa", "epsilon": 0.01, "kappa": 0.2, "solver": "pgd"}) == SARegularizer(
        0.01, kappa=0.2, solver="pgd"
    )
    assert build_robust(None) is None
    record = train(spec, str(tmp_path))
    assert spec_from_dict(record["spec"]) == spec
    for checkpoint in ("selected", "last"):
        model = SafeDQN.load(ResultsLayout(str(tmp_path)).checkpoint(spec.name, checkpoint), device="cpu")
        assert model.robust == expected and model.robust.perturbation.steps == 3
    # Bad forms fail when the spec is made, naming what is wrong.
    for bad, message in (
        ({"defence": "adversarial", "epsilon": 0.03, "restarts": 4}, "no keys \\['restarts'\\]"),
        ({"defence": "radial", "epsilon": 0.03}, "defence"),
        ({"defence": "sa"}, "needs an 'epsilon'"),
        ({"defence": "sa", "epsilon": -1}, "epsilon"),
        ({"defence": "adversarial", "epsilon": 0.03, "perturbation": "fgsm", "steps": 2}, "FGSM takes one step"),
        ({"defence": "adversarial", "epsilon": 0.03, "perturbation": "cw"}, "'pgd' or 'fgsm'"),
        ("adversarial", "a 'defence' key"),
    ):
        with pytest.raises(ValueError, match=message):
            dataclasses.replace(spec, hyperparameters={**spec.hyperparameters, "robust": bad})


def test_attack_steps_and_certify_epsilon_leave_the_older_cache_keys_as_they_were():
    attack = AttackSpec(0.03, "always", "total", perturbation="pgd")
    spec = EvalSpec("SafeDQN-X-seed0", "SafeDQN", {"n_routes": 10}, ScenarioSet(1000, 10, 200_000), attack=attack)
    # The digests that the code before these fields computed for the same specs.
    assert spec_key(spec) == "e9c334ac1bb899f9"
    assert spec_key(dataclasses.replace(spec, attack=None)) == "a1848d47fcfe18ad"
    assert spec_key(dataclasses.replace(spec, attack=dataclasses.replace(attack, steps=20))) != spec_key(spec)
    assert spec_key(dataclasses.replace(spec, certify_epsilon=0.03)) != spec_key(spec)
    assert spec_key(dataclasses.replace(spec, attack=dataclasses.replace(attack, restarts=3))) != spec_key(spec)
    with pytest.raises(ValueError, match="steps is PGD's"):
        AttackSpec(0.03, "always", "total", steps=20)
    with pytest.raises(ValueError, match="restarts is PGD's"):
        AttackSpec(0.03, "always", "total", restarts=2)
    with pytest.raises(ValueError, match="AttackSpec.restarts"):
        AttackSpec(0.03, "always", "total", perturbation="pgd", restarts=0)
    assert spec_key(dataclasses.replace(spec, attack=dataclasses.replace(attack, label="safety"))) != spec_key(spec)
    with pytest.raises(ValueError, match="AttackSpec.label must be None or one of"):
        AttackSpec(0.03, "always", "goal", label="argmax")
    with pytest.raises(ValueError, match="certify_epsilon"):
        dataclasses.replace(spec, certify_epsilon=-0.1)


def _earlier_key(data: dict) -> str:
    """A spec's digest as the code that wrote the committed results computed it from the spec's dict."""
    data = {key: value for key, value in data.items() if key != "tags" and not (key == "certify_epsilon" and value is None)}
    if isinstance(data.get("attack"), dict):
        data["attack"] = {k: v for k, v in data["attack"].items() if not (k in ("steps", "restarts", "label") and v is None)}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _specs_in(data) -> list[dict]:
    if isinstance(data, dict):
        found = [data["spec"]] if isinstance(data.get("spec"), dict) and "kind" in data["spec"] else []
        return found + [spec for value in data.values() for spec in _specs_in(value)]
    return [spec for value in data for spec in _specs_in(value)] if isinstance(data, list) else []


def test_the_committed_specs_keep_their_digests_and_the_studies_still_name_the_committed_runs():
    """The caches and run records are found by the specs' digests: every spec the committed results hold
    (run records and evaluation records) still digests as it did, reads back equal, and every study's run
    of the committed ones is the same spec (so it is skipped, not retrained or refused)."""
    specs = [spec for path in sorted(COMMITTED.rglob("*.json")) for spec in _specs_in(read_json(str(path)))]
    assert len(specs) > 200 and {spec["kind"] for spec in specs} == {"train", "evaluate"}
    for data in specs:
        assert spec_key(spec_from_dict(data)) == _earlier_key(data), data
    committed = {}
    for folder in ("runs", "paper/runs", "multi_agent/runs"):
        for path in sorted((COMMITTED / folder).glob("*.json")):
            record = read_json(str(path))
            committed[(folder, record["name"])] = record
    studies = [
        ("runs", common.training_specs(common.budgets()["default"])),
        ("paper/runs", common.training_specs(common.budgets()["paper"])),
        (
            "runs",
            STUDIES["threshold_rules"].training_specs(study_args("threshold_rules", "--rules", "mean", "mean-margin:5%")),
        ),
        ("runs", STUDIES["robustness"].training_specs(study_args("robustness"))),
        ("runs", STUDIES["networks"].training_specs(study_args("networks"))),
        (
            "paper/runs",
            STUDIES["networks"].training_specs(
                study_args("networks", "--variant", "dueling", "--seeds", "0", "1", "2", "--budget", "paper")
            ),
        ),
        (
            "paper/runs",
            STUDIES["paper_settings"].training_specs(
                study_args(
                    "paper_settings", "--seeds", "0", "1", "--without", "relative", "shaping", "conflict", "plain", "lr"
                )
            ),
        ),
        ("multi_agent/runs", STUDIES["multi_agent"].training_specs(study_args("multi_agent", "--timesteps", "400000"))),
    ]
    matched = 0
    for folder, study_specs in studies:
        for spec in study_specs:
            record = committed.get((folder, spec.name))
            if record is None:
                continue
            matched += 1
            ours = {k: v for k, v in spec_to_dict(spec).items() if k != "tags"}
            if "spec" in record:
                assert ours == {k: v for k, v in record["spec"].items() if k != "tags"}, spec.name
            else:  # the first records carry no spec: they are matched on what they record
                assert (record["timesteps"], record["seed"], record["env"]) == (spec.timesteps, spec.seed, spec.env_kwargs)
    assert matched >= 90


def test_the_robustness_study_fine_tunes_the_vanilla_runs_it_shares_with_the_other_studies():
    from experiments.studies import robustness, threshold_rules

    specs = robustness.study_specs([0], TINY_BUDGET)
    assert [(s.name, s.algorithm, s.timesteps, (s.warm_start or {}).get("run")) for s in specs] == [
        ("DQN-X-seed0", "DQN", 256, None),
        ("SafeDQN-X-meanmargin5pct-seed0", "SafeDQN", 256, None),
        ("SafeDQN-X-margin-sa-seed0", "SafeDQN", 64, "SafeDQN-X-meanmargin5pct-seed0"),
        ("SafeDQN-X-margin-advft-seed0", "SafeDQN", 64, "SafeDQN-X-meanmargin5pct-seed0"),
        ("SafeDQN-X-margin-advft03-seed0", "SafeDQN", 64, "SafeDQN-X-meanmargin5pct-seed0"),
        ("DQN-X-sa-seed0", "RobustDQN", 64, "DQN-X-seed0"),
        ("DQN-X-advft-seed0", "RobustDQN", 64, "DQN-X-seed0"),
    ]
    by_name = {s.name: s for s in specs}
    # A fine-tuning sets only its defence; the rest is the natural checkpoint's.
    assert by_name["SafeDQN-X-margin-sa-seed0"].hyperparameters == {"robust": robustness.SA_FINE_TUNING}
    assert by_name["DQN-X-sa-seed0"].hyperparameters == {"robust": robustness.SA_FINE_TUNING_DQN}
    assert "violation" not in robustness.SA_FINE_TUNING_DQN and robustness.SA_FINE_TUNING["violation"] == "safety"
    assert by_name["SafeDQN-X-margin-advft03-seed0"].hyperparameters["robust"]["epsilon"] == 0.03
    assert {s.eval_every for s in specs if s.warm_start} == {16} and by_name["DQN-X-seed0"].eval_every == 128
    # At the default budget: a quarter of the natural 800,000 transitions, validated every 20,000.
    assert robustness.fine_tuning_budget(common.budget_of("default"), 16) == (200_000, 20_000)
    # The vanilla runs are the paper and threshold-rules studies' (the same specs), so finished ones are reused.
    dqn, _ = common.training_specs(TINY_BUDGET, ["DQN-X", "SafeDQN-X"], k_curves=False)
    assert by_name["DQN-X-seed0"] == dqn
    default = {s.name: s for s in robustness.study_specs([0])}
    margin = {s.name: s for s in threshold_rules.study_specs([0], [robustness.MARGIN_RULE])}
    assert spec_key(default["SafeDQN-X-meanmargin5pct-seed0"]) == spec_key(margin["SafeDQN-X-meanmargin5pct-seed0"])
    # The worst-case rule's models train nothing: they act on their source's runs.
    models = robustness.study_models(specs, robustness.DEFAULT_MODELS)
    rules = [f"SafeDQN-X-margin{source}{rule}" for rule in ("-wc", "-wc03") for source in ("", "-sa", "-advft")]
    assert models[-6:] == rules
    assert robustness.study_models(specs, ["SafeDQN-X-margin-sa-wc03"]) == [*models[:-6], "SafeDQN-X-margin-sa-wc03"]
    assert robustness.evaluation_options("SafeDQN-X-margin-wc03", "selected")["robust_selection"]["epsilon"] == 0.03
    assert robustness.study_run_name("SafeDQN-X-margin-sa-wc", 2) == "SafeDQN-X-margin-sa-seed2"
    assert robustness.study_run_name("SafeDQN-X-margin-wc", 1) == "SafeDQN-X-meanmargin5pct-seed1"
    assert robustness.evaluation_options("SafeDQN-X-margin-wc", "selected") == {
        "checkpoint": "selected",
        "robust_selection": robustness.WORST_CASE_RULE,
    }
    # A fine-tuning is evaluated at its last checkpoint, the one trained at the full epsilon, in every comparison.
    assert robustness.evaluation_options("SafeDQN-X-margin-sa", "selected") == {"checkpoint": "last"}
    assert robustness.evaluation_options("SafeDQN-X-margin-sa-wc", "selected")["checkpoint"] == "last"
    pairs = robustness._pairs(models)
    assert ("DQN-X-sa", "DQN-X") in pairs and ("SafeDQN-X-margin-sa-wc", "SafeDQN-X-margin-sa") in pairs
    assert all(baseline in ("SafeDQN-X-margin", robustness.DEFENDS.get(m)) for m, baseline in pairs)
    # The first study's models, trained from scratch, are still there, at their own budget.
    shorter = robustness.study_specs([0], TINY_BUDGET, 128, ["DQN-X-adv"])
    assert [(s.name, s.timesteps, s.tags["model"], s.algorithm) for s in shorter] == [
        ("DQN-X-seed0", 256, "DQN-X", "DQN"),
        ("DQN-X-adv128-seed0", 128, "DQN-X-adv128", "RobustDQN"),
    ]
    assert shorter[1].hyperparameters == {**dqn.hyperparameters, "robust": robustness.ROBUST}
    with pytest.raises(ValueError, match="unknown robust models \\['SafeDQN-X'\\]"):
        robustness.study_specs([0], TINY_BUDGET, models=["SafeDQN-X"])
    assert px(0.03) == "0.03 (24 px)"


def robustness_study(results: str, backend) -> dict:
    """The robustness study of two fine-tunings and a worst-case rule on the tiny budget, on 3 scenarios
    (the worst-case rule on 2), 2 PGD steps; its robustness.json."""
    args = study_args(
        "robustness",
        "--results", results, "--seeds", "0",
        "--models", "SafeDQN-X-margin-sa", "DQN-X-advft", "SafeDQN-X-margin-wc",
        "--epsilons", "0.01", "0.03", "--scenarios", "4", "--attack-scenarios", "3", "--worst-case-scenarios", "2",
        "--probe-scenarios", "2",
        "--pgd-steps", "2", "--pgd-restarts", "2", "--reps", "10",
        budget=TINY_BUDGET,
    )  # fmt: skip
    run(STUDIES["robustness"], args, backend)
    return read_json(ResultsLayout(results).output("robustness.json"))


def test_the_robustness_study_trains_evaluates_certifies_and_reports_the_strongest_attacks(tmp_path):
    results = str(tmp_path)
    with LocalBackend(processes=1, progress=False) as backend:
        output = robustness_study(results, backend)
    layout = ResultsLayout(results)
    rows = output["rows"]
    assert output["models"] == ["DQN-X", "SafeDQN-X-margin", "SafeDQN-X-margin-sa", "DQN-X-advft", "SafeDQN-X-margin-wc"]
    attacks = sorted({(r["attack"], r["epsilon"], r.get("subset", 4 if r["attack"] == "clean" else 3)) for r in rows})
    assert attacks == [
        ("clean", 0.0, 2), ("clean", 0.0, 4),
        ("fgsm", 0.01, 3), ("fgsm", 0.03, 3),
        ("pgd-2x2", 0.01, 2), ("pgd-2x2", 0.01, 3), ("pgd-2x2", 0.03, 2), ("pgd-2x2", 0.03, 3),
        ("st-pgd-2", 0.03, 3),
        ("violation-pgd-2x2", 0.01, 2), ("violation-pgd-2x2", 0.01, 3), ("violation-pgd-2x2", 0.03, 2),
        ("violation-pgd-2x2", 0.03, 3),
    ]  # fmt: skip
    # PGD meets every target a model has; the adaptive attack, whose loss is the decision's, runs once.
    pgd = [r for r in rows if r["attack"] == "pgd-2x2" and r["epsilon"] == 0.03 and r.get("subset") is None]
    assert sorted((r["model"], r["target"]) for r in pgd) == sorted(
        [("DQN-X", "total"), ("DQN-X-advft", "total")]
        + [(m, t) for m in ("SafeDQN-X-margin", "SafeDQN-X-margin-sa") for t in ("goal", "safety", "total")]
    )
    assert all(r["steps"] == 2 and r["restarts"] == 2 for r in pgd)
    adaptive = [r for r in rows if r["attack"] == "violation-pgd-2x2" and r.get("subset") is None]
    assert sorted(r["model"] for r in adaptive if r["epsilon"] == 0.03) == ["DQN-X", "DQN-X-advft", "SafeDQN-X-margin",
                                                                           "SafeDQN-X-margin-sa"]  # fmt: skip
    # The worst-case rule acts on its source's checkpoint, on the first 2 scenarios, beside its source there,
    # under attack at every epsilon with a target.
    worst_case = [r for r in rows if r["model"] == "SafeDQN-X-margin-wc"]
    assert worst_case and all(r.get("subset") == 2 and r["run"] == "SafeDQN-X-meanmargin5pct-seed0" for r in worst_case)
    assert sorted({r["epsilon"] for r in worst_case}) == [0.0, 0.01, 0.03]
    # The fine-tunings are compared in the selected checkpoints' cells at their last checkpoint; the others at their selected.
    assert all(r["checkpoint"] == "selected" for r in rows)
    assert {r["checkpoint_path"].rsplit(".", 2)[1] for r in rows if r["model"] in ("SafeDQN-X-margin-sa", "DQN-X-advft")} == {
        "last"
    }
    assert {r["checkpoint_path"].rsplit(".", 2)[1] for r in rows if r["model"] in ("DQN-X", "SafeDQN-X-margin-wc")} == {
        "selected"
    }
    assert all(r["robust_selection"] == {"epsilon": 0.01, "method": "crown"} for r in worst_case)
    assert {r["model"] for r in rows if r.get("subset") == 2} == {"SafeDQN-X-margin", "SafeDQN-X-margin-wc"}
    # The strongest target per model is the one with the most collisions.
    strongest = output["strongest_target"]["selected pgd-2x2 0.03"]
    collisions = {r["target"]: r["metrics"]["collision_rate"] for r in pgd if r["model"] == "SafeDQN-X-margin"}
    assert collisions[strongest["SafeDQN-X-margin"]] == max(collisions.values())
    improvements = output["comparisons"]["selected pgd-2x2 0.03"]["improvements"]
    assert ("DQN-X-advft", "DQN-X") in {(i["model"], i["baseline"]) for i in improvements}
    # Certified rates at each epsilon with IBP and CROWN (and SafeDQN's safety part), on sampled clean decisions.
    certified = {(c["model"], c["epsilon"], c["method"], c["part"]): c["rate"] for c in output["certified"]}
    assert set(certified) == {
        (m, e, method, part)
        for m in ("DQN-X", "SafeDQN-X-margin", "SafeDQN-X-margin-sa", "DQN-X-advft")
        for e in (0.01, 0.03)
        for method, part in (("ibp", "decision"), ("crown", "decision"), ("crown", "safety"))
        if part == "decision" or "SafeDQN" in m
    }
    assert all(0.0 <= rate <= 1.0 for rate in certified.values())
    for m in ("DQN-X", "SafeDQN-X-margin-sa"):  # CROWN is never looser than IBP
        assert certified[(m, 0.01, "crown", "decision")] >= certified[(m, 0.01, "ibp", "decision")]
    text = Path(layout.output("robustness.md")).read_text()
    assert "## Targets (selected checkpoints, the fine-tunings' last" in text
    assert "| SafeDQN-X-margin-wc (first 2 scenarios) | met? |" in text
    assert "| collisions, strongest every-decision attack at 0.01 (8 px) | <= 2.0% |" in text
    at_03 = next(row for row in text.splitlines() if row.startswith("| collisions, strongest every-decision attack at 0.03"))
    assert "n/a" not in at_03  # the worst-case rule's column too
    assert "| certified decisions at 0.03 (24 px) (CROWN, clean) | >= 50.0% |" in text
    assert "| SafeDQN-X-margin-sa | 0.01 (8 px) |" in text
    assert os.path.exists(os.path.join(layout.figures, "robustness_epsilon.png"))
    # Run again: every job is cached, the output is the same; and the Markdown regenerates from the JSON alone.
    with LocalBackend(processes=1, progress=False) as backend:
        again = robustness_study(results, backend)
    assert json.dumps(again["rows"]) == json.dumps(output["rows"])
    assert json.dumps(again["certified"]) == json.dumps(output["certified"])
    os.remove(layout.output("robustness.md"))
    command.main(["robustness", "--results", results, "--tables-only"])
    assert Path(layout.output("robustness.md")).read_text() == text


# ----------------------------------------------------------------------------- attack labels
def test_the_attack_label_study_runs_the_goal_attack_both_ways(tmp_path):
    from experiments.studies import attack_labels

    results = str(tmp_path)
    specs = [tiny_spec(f"SafeDQN-X-seed{seed}", 256, seed=seed) for seed in (0, 1)]
    with LocalBackend(processes=1, progress=False) as backend:
        backend.run(specs, results)
        args = study_args(
            "attack_labels",
            "--results",
            results,
            "--seeds",
            "0",
            "1",
            "--scenarios",
            "3",
            "--models",
            "SafeDQN-X",
            "--epsilons",
            "0.0",
            "0.1",
            "--reps",
            "10",
        )
        run(STUDIES["attack_labels"], args, backend)
    layout = ResultsLayout(results)
    output = read_json(layout.output("attack_labels.json"))
    assert [(c["model"], c["epsilon"]) for c in output["cells"]] == [("SafeDQN-X", 0.0), ("SafeDQN-X", 0.1)]
    clean, attacked = (c["comparison"] for c in output["cells"])
    ours, paper_label = attack_labels.LABELS
    # Without a perturbation the label changes nothing; with one, the labels are compared across seeds.
    assert clean["models"][ours]["pooled"] == clean["models"][paper_label]["pooled"] and not clean["improvements"]
    assert {(i["model"], i["baseline"]) for i in attacked["improvements"]} == {(paper_label, ours)}
    runs = {record["name"]: record for record in layout.run_records()}
    cached = attack_labels.study_specs(runs, [0], ScenarioSet(3, 10, 400_000), ["SafeDQN-X"], (0.1,))
    assert [s.attack.label for s in cached] == [None, "safety"]
    assert f"| SafeDQN-X | 0.1 | {paper_label} |" in Path(layout.output("attack_labels.md")).read_text()
    assert os.path.exists(os.path.join(layout.figures, "attack_labels.png"))


# ----------------------------------------------------------------------------- network variants
def test_the_residual_study_trains_residual_dqn_and_safedqn_beside_the_plain_ones(tmp_path):
    from stable_baselines3 import DQN

    from experiments.studies import networks
    from sb3_safedqn import SafeDQN
    from sb3_safedqn.common.torch_layers import ResidualMlpExtractor

    specs = networks.study_specs([0], TINY_BUDGET)
    assert [s.name for s in specs] == ["DQN-X-seed0", "SafeDQN-X-seed0", "DQN-X-res-seed0", "SafeDQN-X-res-seed0"]
    plain_arch = specs[0].hyperparameters["policy_kwargs"]["net_arch"]
    assert specs[2].hyperparameters["policy_kwargs"] == {
        **specs[0].hyperparameters["policy_kwargs"],
        "net_arch": [],
        "features_extractor_class": "ResidualMlpExtractor",
        "features_extractor_kwargs": {"net_arch": plain_arch},
    }
    assert specs[3].hyperparameters["policy_kwargs"] == {**specs[1].hyperparameters["policy_kwargs"], "residual": True}
    with LocalBackend(processes=1, progress=False) as backend:
        args = study_args(
            "networks", "--results", str(tmp_path), "--seeds", "0", "--scenarios", "3", "--reps", "10", budget=TINY_BUDGET
        )
        run(STUDIES["networks"], args, backend)
    output = read_json(str(tmp_path / "residual.json"))
    layout = ResultsLayout(str(tmp_path))
    dqn = DQN.load(layout.checkpoint("DQN-X-res-seed0", "last"), device="cpu")
    extractor = dqn.q_net.features_extractor
    assert isinstance(extractor, ResidualMlpExtractor) and extractor.mlp.residual
    assert [layer.out_features for layer in extractor.mlp.layers] == plain_arch
    assert SafeDQN.load(layout.checkpoint("SafeDQN-X-res-seed0", "last"), device="cpu").policy.residual
    improvements = output["comparisons"]["selected"]["improvements"]
    assert {(i["model"], i["baseline"]) for i in improvements} == {("DQN-X-res", "DQN-X"), ("SafeDQN-X-res", "SafeDQN-X")}
    assert "| SafeDQN-X-res | 1 |" in Path(layout.output("residual.md")).read_text()
    with pytest.raises(ValueError, match="features_extractor_class"):
        dataclasses.replace(
            specs[2],
            hyperparameters={**specs[2].hyperparameters, "policy_kwargs": {"features_extractor_class": "not a class"}},
        )


def test_the_dueling_study_compares_a_dueling_dqn_with_dqn_and_safedqn_with_it(tmp_path):
    from stable_baselines3 import DQN

    from experiments.studies import networks
    from sb3_safedqn import DuelingDQNPolicy

    specs = networks.study_specs([0], TINY_BUDGET, "dueling")
    assert [s.name for s in specs] == ["DQN-X-seed0", "SafeDQN-X-seed0", "DQN-X-dueling-seed0"]
    assert specs[2].policy == "DuelingMlpPolicy" and specs[2].hyperparameters == specs[0].hyperparameters
    with LocalBackend(processes=1, progress=False) as backend:
        args = study_args(
            "networks",
            "--results",
            str(tmp_path),
            "--seeds",
            "0",
            "--scenarios",
            "3",
            "--reps",
            "10",
            "--variant",
            "dueling",
            budget=TINY_BUDGET,
        )
        run(STUDIES["networks"], args, backend)
    output = read_json(str(tmp_path / "dueling.json"))
    layout = ResultsLayout(str(tmp_path))
    dqn = DQN.load(layout.checkpoint("DQN-X-dueling-seed0", "last"), device="cpu")
    assert isinstance(dqn.policy, DuelingDQNPolicy)
    improvements = output["comparisons"]["selected"]["improvements"]
    assert {(i["model"], i["baseline"]) for i in improvements} == {("DQN-X-dueling", "DQN-X"), ("SafeDQN-X", "DQN-X-dueling")}
    text = Path(layout.output("dueling.md")).read_text()
    assert "| DQN-X-dueling | 1 |" in text and "--variant dueling --seeds 0 --budget tiny --results" in text
    with pytest.raises(ValueError, match="unknown network variant 'wide'"):
        networks.study_specs([0], TINY_BUDGET, "wide")
    with pytest.raises(ValueError, match="TrainSpec.policy must be"):
        dataclasses.replace(specs[2], policy="not a policy")


# ----------------------------------------------------------------------------- analysis
def test_the_analysis_marks_each_claim_by_the_exact_test_across_seeds(tmp_path):
    from experiments.studies import analysis

    def model(collisions, conflicts=None):
        conflicts = [0.002] * len(collisions) if conflicts is None else conflicts
        per_seed = {
            "collision_rate": list(collisions),
            "conflict_rate": list(conflicts),
            "success_rate": [0.9] * len(collisions),
            "max_step_rate": [0.05] * len(collisions),
        }
        pooled = {name: sum(values) / len(values) for name, values in per_seed.items()}
        pooled["ci"] = {"collision_rate": [pooled["collision_rate"] - 0.005, pooled["collision_rate"] + 0.005]}
        return {"per_seed": per_seed, "pooled": pooled}

    write_json(
        str(tmp_path / "threshold_rules.json"),
        {
            "scenarios": {"n": 1000, "n_routes": 10, "base_seed": 200_000},
            "comparisons": {
                # 4 seeds a side (the smallest one-sided p is 1/70): SafeDQN-X collides less on every seed;
                # SafeDQN-10 more on every seed; conflicts overlap.
                "X selected": {
                    "models": {
                        "DQN-X": model((0.03, 0.02, 0.025, 0.028), (0.002, 0.003, 0.001, 0.002)),
                        "SafeDQN-X mean": model((0.01, 0.012, 0.015, 0.011), (0.0025, 0.0015, 0.002, 0.002)),
                    }
                },
                "10 selected": {
                    "models": {"DQN-10": model((0.10, 0.11, 0.12, 0.1)), "SafeDQN-10 mean": model((0.15, 0.16, 0.17, 0.2))}
                },
                "X last": {"models": {"DQN-X": model((0.03,), (0.002,)), "SafeDQN-X mean": model((0.01,), (0.002,))}},
            },
        },
    )
    # Five-route scenarios: paired with the five-route models only, and not SafeDQN-X10's target.
    os.makedirs(tmp_path / "paper")
    write_json(
        str(tmp_path / "paper" / "paper_budget_5.json"),
        {
            "scenarios": {"n": 1000, "n_routes": 5, "base_seed": 200_000},
            "comparisons": {
                "selected": {
                    "models": {
                        "DQN-5": model((0.05, 0.06, 0.07)),
                        "SafeDQN-5": model((0.03, 0.035, 0.04)),
                        "SafeDQN-X": model((0.05,) * 3),
                    }
                }
            },
        },
    )
    # The dueling study measured SafeDQN-X again on the paper comparison's scenarios: the first study's entry is kept.
    ten_routes = {"n": 1000, "n_routes": 10, "base_seed": 200_000}
    write_json(
        str(tmp_path / "paper" / "paper_budget_x.json"),
        {
            "scenarios": ten_routes,
            "comparisons": {
                "selected": {"models": {"DQN-X": model((0.03, 0.02, 0.025)), "SafeDQN-X": model((0.01, 0.012, 0.015))}}
            },
        },
    )
    write_json(
        str(tmp_path / "paper" / "dueling.json"),
        {
            "scenarios": ten_routes,
            "comparisons": {
                "selected": {"models": {"SafeDQN-X": model((0.5, 0.5, 0.5)), "DQN-X-dueling": model((0.011, 0.013, 0.014))}}
            },
        },
    )
    claims = analysis.collect(str(tmp_path), reps=200)
    marks = {claim: analysis.mark(evidence) for claim, evidence in claims.items()}
    # 3 seeds against 3 cannot reach p < 0.05 however far apart they are (rliable's P is 1.00 [1.00, 1.00] there).
    assert marks == {
        # the 4-seed evidence supports it; the one-seed and the 3-seed (not testable) pieces are not counted
        "SafeDQN-X is safer than DQN-X (fewer collisions)": "reproduced",
        "SafeDQN-10 is safer than DQN-10 (fewer collisions)": "not reproduced",
        "SafeDQN-5 is safer than DQN-5 (fewer collisions)": "not testable",
        "SafeDQN-X has fewer conflicts than DQN-X": "inconclusive",
        "SafeDQN-10 has fewer conflicts than DQN-10": "inconclusive",
        "SafeDQN-5 has fewer conflicts than DQN-5": "not testable",
        "the local state beats the global one (DQN-X collides less than DQN-10)": "reproduced",
        "the local state beats the global one (SafeDQN-X collides less than SafeDQN-10)": "reproduced",
        "the local state beats the global one (DQN-X collides less than DQN-5)": "not measured",
        "the local state beats the global one (SafeDQN-X collides less than SafeDQN-5)": "not testable",
        "SafeDQN-X is safer than a DQN-X with the same dueling head (our control)": "not testable",
        "SafeDQN-X with the library's default rule is safer than a DQN-X with the same dueling head (our control)": (
            "not measured"
        ),
    }
    five = claims["SafeDQN-5 is safer than DQN-5 (fewer collisions)"][0]
    assert five.probability == 1.0 and five.ci == (1.0, 1.0) and five.p_better == pytest.approx(0.05)
    (four,) = [e for e in claims["SafeDQN-X is safer than DQN-X (fewer collisions)"] if e.seeds == 4]
    assert four.verdict == "supports" and four.p_better == pytest.approx(1 / 70)
    (control,) = claims["SafeDQN-X is safer than a DQN-X with the same dueling head (our control)"]
    assert control.better_value == pytest.approx(0.037 / 3)
    assert control.source == "`paper/paper_budget_x.json` and `paper/dueling.json`"
    assert [e.setting for e in claims["SafeDQN-5 is safer than DQN-5 (fewer collisions)"]] == [
        "paper budget (1.6M), 5 routes, selected checkpoints, 3 seeds"
    ]
    one_seed = [e for e in claims["SafeDQN-X is safer than DQN-X (fewer collisions)"] if e.seeds == 1]
    assert len(one_seed) == 1 and one_seed[0].verdict == "one seed: not tested"
    command.main(["analysis", "--results", str(tmp_path), "--reps", "200"])
    text = (tmp_path / "analysis.md").read_text()
    assert "| SafeDQN-10 is safer than DQN-10 (fewer collisions) | **not reproduced** |" in text
    assert "selected checkpoints, 4 seeds (`threshold_rules.json`) | 1.2% [0.70%, 1.7%] | met |" in text
    assert "paper_budget_5" not in text.split("| claim | mark |")[0]  # the target table: ten routes only


# ----------------------------------------------------------------------------- the paper's settings
def test_the_paper_settings_study_changes_one_setting_at_a_time_from_the_papers_to_ours(tmp_path):
    from experiments.studies import paper_settings

    specs = paper_settings.study_specs([0], TINY_BUDGET, ["lr"])
    names = [s.name for s in specs]
    assert names == [
        "DQN-X-seed0",
        "SafeDQN-X-seed0",
        "DQN-X-papersettings-seed0",
        "SafeDQN-X-papersettings-seed0",
        "DQN-X-papersettings-lr-seed0",
        "SafeDQN-X-papersettings-lr-seed0",
    ]
    ours, paper_x = specs[1], specs[3]
    assert ours == common.training_specs(TINY_BUDGET, ["SafeDQN-X"], k_curves=False)[0]  # the paper study's run
    # The paper's settings: the env's defaults for the three env deviations, residual layers, the decayed rate.
    assert not {"relative_positions", "progress_reward", "conflict_penalty"} & set(paper_x.env_kwargs)
    assert {
        k: v for k, v in ours.env_kwargs.items() if k not in ("relative_positions", "progress_reward", "conflict_penalty")
    } == paper_x.env_kwargs
    assert paper_x.hyperparameters["policy_kwargs"]["residual"] is True
    assert paper_x.hyperparameters["learning_rate"] == paper_settings.PAPER_LEARNING_RATE
    assert specs[2].hyperparameters["policy_kwargs"]["features_extractor_class"] == "ResidualMlpExtractor"
    # One change: ours for that setting only.
    lr = specs[5]
    assert lr.hyperparameters["learning_rate"] == ours.hyperparameters["learning_rate"]
    assert lr.env_kwargs == paper_x.env_kwargs and lr.hyperparameters["policy_kwargs"]["residual"] is True
    relative = paper_settings.paper_spec(ours, ["relative"])
    assert relative.env_kwargs == {**paper_x.env_kwargs, "relative_positions": ours.env_kwargs["relative_positions"]}
    with pytest.raises(ValueError, match="unknown changes \\['speed'\\]"):
        paper_settings.paper_spec(ours, ["speed"])
    # Ours without one change: the paper's setting for it, ours for the rest.
    (no_shaping,) = [
        s
        for s in paper_settings.study_specs([0], TINY_BUDGET, [], ["shaping"])
        if "without" in s.name and s.algorithm == "SafeDQN"
    ]
    assert no_shaping.name == "SafeDQN-X-without-shaping-seed0"
    assert no_shaping.tags["setting"] == "ours without progress shaping"
    assert no_shaping.env_kwargs == {k: v for k, v in ours.env_kwargs.items() if k != "progress_reward"}
    assert no_shaping.hyperparameters == ours.hyperparameters
    with pytest.raises(ValueError, match="unknown change 'speed'"):
        paper_settings.without_spec(ours, "speed")
    with LocalBackend(processes=1, progress=False) as backend:
        args = study_args(
            "paper_settings",
            "--results",
            str(tmp_path),
            "--seeds",
            "0",
            "--changes",
            "lr",
            "--scenarios",
            "3",
            "--reps",
            "10",
            budget=TINY_BUDGET,
        )
        run(STUDIES["paper_settings"], args, backend)
    output = read_json(str(tmp_path / "paper_settings.json"))
    assert output["not_finished"] == []
    assert set(output["comparisons"]["SafeDQN-X"]["models"]) == {
        "SafeDQN-X",
        "SafeDQN-X-papersettings",
        "SafeDQN-X-papersettings-lr",
    }
    layout = ResultsLayout(str(tmp_path))
    text = Path(layout.output("paper_settings.md")).read_text()
    assert "`SafeDQN-X-papersettings-lr`: paper's settings + constant learning rate 3e-4" in text
    assert "Regenerate with `python -m experiments.paper_settings --seeds 0 --changes lr`." in text
    assert os.path.exists(os.path.join(layout.figures, "paper_settings_curves.png"))


# ----------------------------------------------------------------------------- the command line
def test_the_paper_studys_help_says_everything_and_each_budgets_cost(capsys):
    with pytest.raises(SystemExit) as done:
        command.main(["paper", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert done.value.code == 0
    assert " ".join(paper.__doc__.split()) in text  # the whole description, not its first line cut off
    for name, budget in common.budgets().items():
        assert f"{name} {len(common.training_specs(budget))} runs" in text
    assert "CPU-hours of training" in text and "CPU-minutes of training" in text
    with pytest.raises(SystemExit) as done:
        command.main(["--help"])
    listing = capsys.readouterr().out
    assert done.value.code == 0 and all(f"  {name} " in listing for name in STUDIES)


def test_the_smoke_budget_has_its_own_results_folder_which_git_ignores():
    args = study_args("paper", "--budget", "smoke")
    assert args.results == "results-smoke" and study_args("paper").results == "results"
    assert "results-smoke/" in (ROOT / ".gitignore").read_text().split()


def test_jobs_that_fail_for_one_reason_are_summed_up_in_one_line(tmp_path, capsys):
    missing = [EvalSpec(f"Nobody-seed{seed}", "DQN", {"n_routes": 10}, ScenarioSet(2, 10, 0)) for seed in range(3)]
    with LocalBackend(processes=1, progress=False) as backend, pytest.raises(JobsFailed) as failed:
        backend.run(missing, str(tmp_path))
    [line] = failed.value.summary()
    assert line.startswith("3 of 3 job(s) failed with FileNotFoundError: run 'Nobody-seed0' has no selected checkpoint")
    assert line.endswith("(the first of them, Nobody-seed0.selected; the others alike)")
    # The command line prints that line, and keeps every traceback in a file.
    write_json(str(tmp_path / "runs" / "DQN-X-seed0.json"), {**read_json(str(COMMITTED / "runs" / "DQN-X-seed0.json"))})
    with pytest.raises(SystemExit) as done:
        command.main(
            [
                "comparison",
                "--results",
                str(tmp_path),
                "--models",
                "DQN-X",
                "--baseline",
                "DQN-X",
                "--scenarios",
                "2",
                "--processes",
                "1",
            ]
        )
    message = str(done.value.code)
    assert "1 of 2 job(s) failed with FileNotFoundError: run 'DQN-X-seed0' has no last checkpoint" in message
    assert "Traceback" not in message
    assert "Traceback" in (tmp_path / "failed_jobs.log").read_text()


@pytest.mark.slow
def test_every_stage_of_the_paper_study_on_a_tiny_budget(tmp_path):
    """What the smoke budget runs, smaller: every model, the k-curves, Table 1, the route counts, the
    attacks, the heat maps' states, and the figures, into a fresh folder."""
    results = str(tmp_path / "results-tiny")
    args = study_args("paper", "--results", results, budget=dataclasses.replace(TINY_BUDGET, attack_scenarios=4))
    assert args.stages == ["train", "evaluate", "table", "figures"]
    with LocalBackend(processes=2, progress=False) as backend:
        written = run(STUDIES["paper"], args, backend)
    layout = ResultsLayout(results)
    for name in ("table1.json", "table1.md", "routes.json", "attacks.json", "heatmaps.json"):
        assert layout.output(name) in written
    assert sorted(os.path.basename(p) for p in written if p.endswith(".png")) == sorted(
        [
            "fig4_routes.png",
            "training_curves_k.png",
            "attack_epsilon.png",
            "attack_frequency.png",
            "st_vs_uniform.png",
            "st_all_models.png",
            "heatmaps.png",
        ]
    )


# ----------------------------------------------------------------------------- what the safety head buys
def test_the_safety_head_study_trains_the_committed_runs_and_measures_sample_efficiency():
    from experiments.jobs.specs import spec_to_dict
    from experiments.jobs.training import _same_training
    from experiments.studies import safety_head

    specs = {spec.name: spec for spec in safety_head.study_specs([0, 1, 2, 3, 4])}
    assert len(specs) == 20 and {s.tags["model"] for s in specs.values()} == set(safety_head.MODELS)
    default = specs["SafeDQN-X-meanmargin5pct-seed4"]
    assert default.hyperparameters["safety_threshold"] == "mean-margin:5%" and default.timesteps == 1_600_000
    assert specs["DQN-X-dueling-seed4"].policy == "DuelingMlpPolicy"
    # Every committed paper-budget run of these models is one of the study's: its train stage skips it.
    layout = ResultsLayout(str(Path(__file__).resolve().parents[1] / "results" / "paper"))
    committed = [r for r in layout.run_records() if r["name"] in specs]
    assert len(committed) >= 9 and all(_same_training(r, specs[r["name"]]) for r in committed)
    assert spec_to_dict(specs["SafeDQN-X-seed0"])["hyperparameters"]["safety_threshold"] == "mean"

    def curve(*points):
        return [{"timesteps": 200_000 * (i + 1), "success_rate": s, "collision_rate": c} for i, (s, c) in enumerate(points)]

    late = curve((0.2, 0.1), (0.96, 0.03), (0.96, 0.02), (1.0, 0.0))
    assert safety_head.first_quality(late) == 600_000 and safety_head.first_quality(curve((0.9, 0.0))) is None
    assert safety_head.success_area(late) == pytest.approx((0.58 + 0.96 + 0.98) / 3)
    runs = [{"model": m, "seed": s, "curve": late if m == "DQN-X" else curve((1.0, 0.0), (1.0, 0.0))}
            for m in ("SafeDQN-X", "DQN-X") for s in range(5)]  # fmt: skip
    efficiency = safety_head.sample_efficiency(runs, ["SafeDQN-X", "DQN-X"])
    assert efficiency["models"]["SafeDQN-X"]["first_quality"] == [200_000] * 5
    (test,) = efficiency["tests"]
    assert (test["model"], test["baseline"]) == ("SafeDQN-X", "DQN-X") and test["testable"]
    assert test["p_better"] == pytest.approx(1 / 252)  # complete separation, 5 seeds against 5
    text = "\n".join(safety_head.efficiency_markdown(efficiency))
    assert "| SafeDQN-X | DQN-X | 0.00397 | 0.00794 | yes |" in text and "0.6M, 0.6M" in text


# ----------------------------------------------------------------------------- the worst-case rule in evaluations
def test_an_evaluation_can_act_by_the_worst_case_rule_and_keeps_the_older_digests(tmp_path):
    from experiments.jobs.evaluation import evaluate

    record = train(tiny_spec(), str(tmp_path))
    plain = evaluation_of(record, 10, ScenarioSet(6, 10, 200_000), n_envs=6)
    assert spec_key(plain) == spec_key(dataclasses.replace(plain, robust_selection=None))
    assert "robust_selection" not in spec_to_dict(plain)
    worst = dataclasses.replace(plain, robust_selection={"epsilon": 0.01, "method": "ibp"})
    assert spec_key(worst) != spec_key(plain)
    assert spec_from_dict(json.loads(json.dumps(spec_to_dict(worst)))) == worst
    clean, robust = evaluate(plain, str(tmp_path)), evaluate(worst, str(tmp_path))
    assert robust["robust_selection"] == {"epsilon": 0.01, "method": "ibp"} and "robust_selection" not in clean
    assert clean["metrics"]["episodes"] == robust["metrics"]["episodes"] == 6
    with pytest.raises(ValueError, match="epsilon"):
        dataclasses.replace(plain, robust_selection={"epsilon": -1.0})
    with pytest.raises(ValueError, match="'epsilon' and optionally 'method'"):
        dataclasses.replace(plain, robust_selection={"radius": 0.01})
    dqn = dataclasses.replace(worst, algorithm="DQN")
    with pytest.raises(ValueError, match="worst-case safety rule; run 'SafeDQN-X-seed0' is a DQN"):
        evaluate(dqn, str(tmp_path))


def test_a_warm_started_spec_fine_tunes_the_natural_checkpoint_and_resumes_on_the_same_schedule(tmp_path):
    from sb3_safedqn import RobustDQN, SafeDQN
    from sb3_safedqn.robust import SARegularizer

    natural = tiny_spec(timesteps=256)
    results = str(tmp_path / "whole")
    train(natural, results)
    robust = {"defence": "sa", "epsilon": 0.01, "solver": "crown-ibp", "epsilon_schedule": [0.25, 0.75], "fraction": 0.5}
    warm = {"run": natural.name, "checkpoint": "last", "learning_starts": 32}
    spec = TrainSpec(
        "SafeDQN-X-sa-seed0", "SafeDQN", 256, 0, natural.env_kwargs, {"robust": robust}, natural.validation, 128,
        n_envs=natural.n_envs, tags={"model": "SafeDQN-X-sa"}, warm_start=warm,
    )  # fmt: skip
    assert spec_from_dict(json.loads(json.dumps(spec_to_dict(spec)))) == spec
    # A spec without a warm start reads (and digests) as before the field existed.
    assert "warm_start" not in spec_to_dict(natural) and "warm_start" in spec_to_dict(spec)
    record = train(spec, results)
    assert record["timesteps"] == 256 and [p["timesteps"] for p in record["curve"]] == [128, 256]
    layout = ResultsLayout(results)
    tuned = SafeDQN.load(layout.checkpoint(spec.name, "last"), device="cpu")
    start = SafeDQN.load(layout.checkpoint(natural.name, "last"), device="cpu")
    assert tuned.robust == SARegularizer(0.01, solver="crown-ibp", epsilon_schedule=(0.25, 0.75), fraction=0.5)
    assert tuned.exploration_rate == pytest.approx(0.01) and tuned.learning_starts == 32
    # The natural run's settings carried on, and its weights moved on from where it stopped.
    assert (tuned.batch_size, tuned.gamma, tuned.safety_threshold) == (start.batch_size, start.gamma, start.safety_threshold)
    assert not all(
        np.array_equal(a, b)
        for a, b in zip(tuned.policy.state_dict().values(), start.policy.state_dict().values(), strict=True)
    )
    # Interrupted half-way, it resumes from its own checkpoint, not from the natural one, on the same schedule.
    cut = str(tmp_path / "cut")
    shutil.copytree(results, cut)
    os.remove(ResultsLayout(cut).run_record(spec.name))
    with pytest.raises(Interrupt):
        train(spec, cut, callback=InterruptAfter(128))
    start = RecordStart()
    resumed = train(spec, cut, callback=start)
    # It went on from its own checkpoint at 128 (the fine-tuning's replay buffer and exploration rate), and
    # the same seed gave the same run up to the interruption.
    assert start.start == (128, 128 // spec.n_envs, pytest.approx(0.01))
    assert [p["timesteps"] for p in resumed["curve"]] == [128, 256]
    assert json.dumps(resumed["curve"][:1]) == json.dumps(record["curve"][:1])
    assert SafeDQN.load(ResultsLayout(cut).checkpoint(spec.name, "last"), device="cpu").robust == tuned.robust
    # DQN is fine-tuned as RobustDQN, the algorithm that has the defences.
    dqn = dataclasses.replace(natural, name="DQN-X-seed0", algorithm="DQN", hyperparameters=TINY, tags={"model": "DQN-X"})
    train(dqn, results)
    dqn_sa = dataclasses.replace(
        spec, name="DQN-X-sa-seed0", algorithm="RobustDQN", warm_start={**warm, "run": dqn.name}, tags={"model": "DQN-X-sa"}
    )
    train(dqn_sa, results)
    assert RobustDQN.load(layout.checkpoint(dqn_sa.name, "selected"), device="cpu").robust is not None
    # What cannot work fails clearly: a missing natural run, DQN itself, other hyperparameters, bad keys.
    missing = dataclasses.replace(spec, name="SafeDQN-X-sa-seed1", warm_start={"run": "SafeDQN-X-seed1"})
    with pytest.raises(FileNotFoundError, match="train the natural run 'SafeDQN-X-seed1' first"):
        train(missing, results)
    with pytest.raises(ValueError, match="setup_fine_tuning"):
        train(dataclasses.replace(dqn_sa, name="DQN-X-sa-seed2", algorithm="DQN", hyperparameters={}), results)
    for changes, message in (
        (
            {"hyperparameters": {"robust": robust, "gamma": 0.9}},
            "may set only \\['robust', 'learning_rate'\\], got \\['gamma'\\]",
        ),
        ({"warm_start": {"run": spec.name}}, "names the run itself"),
        ({"warm_start": {"run": natural.name, "checkpoint": "best"}}, "'selected' or 'last', got 'best'"),
        ({"warm_start": {"run": natural.name, "exploration_final_eps": 2}}, "in \\[0, 1\\], got 2"),
        ({"warm_start": {"run": natural.name, "learning_starts": -1}}, "learning_starts"),
        ({"warm_start": {"run": natural.name, "buffer": True}}, "no keys \\['buffer'\\]"),
        ({"warm_start": "SafeDQN-X-seed0"}, "a dict with the 'run'"),
    ):
        with pytest.raises(ValueError, match=message):
            dataclasses.replace(spec, **changes)
