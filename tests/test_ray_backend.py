"""The Ray backend on a local Ray (one start for the module): the local runner's records, retries, resume, both storages."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import command
from experiments.jobs import cli
from experiments.jobs.records import ResultsLayout, read_json, write_json
from experiments.jobs.runner import JobsFailed, LocalBackend, RayBackend, execute, make_backend
from experiments.jobs.specs import EvalSpec, ScenarioSet, TrainSpec, training_spec
from experiments.jobs.training import train
from experiments.studies import STUDIES, common
from experiments.studies.study import run
from tests.callbacks import Interrupt, InterruptAfter

ROOT = Path(__file__).resolve().parents[1]
TINY = {"learning_starts": 64, "buffer_size": 2000, "batch_size": 16}
TINY_BUDGET = common.Budget(
    "tiny", 256, (0,), 128, 256, 128, 4, table_scenarios=4, validation_scenarios=4, hyperparameters=TINY
)
MODELS = ["SafeDQN-X"]


def reproduce(results: str, backend) -> None:
    """The paper study's Table 1 of SafeDQN-X on the tiny budget."""
    _, args = command.parse(
        STUDIES["paper"],
        ["--results", results, "--stages", "train,evaluate,table", "--parts", "table1"],
        "python -m experiments paper",
    )
    args.budget, args.models, args.k_curves = TINY_BUDGET, MODELS, False
    run(STUDIES["paper"], args, backend)


def test_importing_the_experiments_does_not_import_ray():
    code = "import sys, experiments.command, experiments.jobs.runner; sys.exit('ray' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "envs"), os.environ.get("PYTHONPATH", "")])}
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env).returncode == 0


ray = pytest.importorskip("ray")


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    """One local Ray of 2 CPUs for the module, stopped at its end."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    yield
    ray.shutdown()
    assert not ray.is_initialized()


def tiny_spec(name: str = "SafeDQN-X-seed0", timesteps: int = 256) -> TrainSpec:
    return training_spec(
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


def without_times(records: list[dict]) -> str:
    """Records as JSON (NaN is a value there), without the wall times, which differ from run to run."""
    return json.dumps([{key: value for key, value in record.items() if key != "seconds"} for record in records])


def outputs(results: Path) -> dict[str, str]:
    layout = ResultsLayout(str(results))
    cache = results / "cache" / "evaluations"
    return {
        "runs": without_times(layout.run_records()),
        "table": json.dumps(read_json(layout.output("table1.json"))),
        # (a cached evaluation also holds its checkpoint's digest, and a zip holds the time it was written)
        "cache": json.dumps({path.name: read_json(str(path))["record"] for path in sorted(cache.glob("*.json"))}),
    }


@pytest.fixture(scope="module")
def local_outputs(tmp_path_factory):
    results = tmp_path_factory.mktemp("local")
    with LocalBackend(processes=1, progress=False) as backend:
        reproduce(str(results), backend)
    assert backend.job_cpu_seconds > 0
    return outputs(results)


@pytest.mark.parametrize("storage", ["shared", "driver"])
def test_the_ray_backend_gives_the_local_backends_records(storage, local_outputs, tmp_path):
    results, workers = tmp_path / "results", tmp_path / "workers"
    with RayBackend(storage=storage, progress=False, worker_dir=str(workers)) as backend:
        reproduce(str(results), backend)
    assert outputs(results) == local_outputs and backend.job_cpu_seconds > 0
    layout = ResultsLayout(str(results))
    for which in ("selected", "last"):
        assert os.path.getsize(layout.checkpoint("SafeDQN-X-seed0", which)) > 0
    if storage == "driver":  # everything came back to the driver; the workers kept nothing of finished jobs
        assert not [files for _, _, files in os.walk(workers) if files]
    # Run again: finished runs and evaluations are skipped, with the same outputs.
    record = layout.run_record("SafeDQN-X-seed0")
    mtime = os.path.getmtime(record)
    with RayBackend(storage=storage, progress=False, worker_dir=str(workers)) as backend:
        reproduce(str(results), backend)
    assert os.path.getmtime(record) == mtime and outputs(results) == local_outputs


def failing_then_working(spec, results):
    """A job that fails on its first attempt at a training spec (and always at a missing checkpoint)."""
    marker = os.path.join(results, f"{spec.name}.attempted") if isinstance(spec, TrainSpec) else None
    if marker is not None and not os.path.exists(marker):
        open(marker, "w").close()
        raise RuntimeError("a transient failure")
    return {"name": spec.name} if marker is not None else execute(spec, results)


def test_a_failed_job_is_reported_and_retried_once_and_the_others_finish(tmp_path, capsys):
    missing = EvalSpec("Nobody-seed0", "DQN", {"n_routes": 10}, ScenarioSet(2, 10, 0))
    with RayBackend(progress=False, job=failing_then_working) as backend, pytest.raises(JobsFailed) as failed:
        backend.run([missing, tiny_spec()], str(tmp_path))
    [(spec, text)] = failed.value.failures
    assert spec == missing and "FileNotFoundError" in text and "Nobody-seed0" in str(failed.value)
    printed = capsys.readouterr().out
    assert "job 0 (EvalSpec Nobody-seed0.selected) failed (attempt 1); retrying" in printed
    assert "job 0 (EvalSpec Nobody-seed0.selected) failed (attempt 2); the others go on" in printed
    # The training job failed once, with its traceback shown, and its retry succeeded.
    assert "job 1 (TrainSpec SafeDQN-X-seed0) failed (attempt 1); retrying" in printed and "a transient failure" in printed
    assert "job 1 (TrainSpec SafeDQN-X-seed0) failed (attempt 2)" not in printed
    with RayBackend(progress=False, job=failing_then_working) as backend:
        assert backend.run([tiny_spec("Other-seed0")], str(tmp_path)) == [{"name": "Other-seed0"}]


def interrupted_once(spec, results):
    """Train; the first attempt (no checkpoint yet) is interrupted after its first checkpoint. Records where it started."""
    state = os.path.join(ResultsLayout(results).work_dir(spec.name), "state.json")
    if not os.path.exists(state):
        train(spec, results, callback=InterruptAfter(128))
    started_at = read_json(state)["timesteps"]
    return {**train(spec, results), "started_at": started_at}


@pytest.mark.parametrize("storage", ["shared", "driver"])
def test_an_interrupted_training_job_continues_from_its_checkpoint(storage, tmp_path):
    with RayBackend(storage=storage, progress=False, job=interrupted_once, worker_dir=str(tmp_path / "workers")) as backend:
        [record] = backend.run([tiny_spec()], str(tmp_path / "results"))
    # The retry resumed at the checkpoint of 128 transitions (with driver storage: on the node that held it).
    assert record["started_at"] == 128 and record["timesteps"] == 256
    assert [p["timesteps"] for p in record["curve"]] == [128, 256]
    written = read_json(ResultsLayout(str(tmp_path / "results")).run_record(record["name"]))
    assert json.dumps(written["curve"]) == json.dumps(record["curve"])  # as JSON: NaN is a value there


def test_an_interrupted_run_of_the_local_backend_resumes_on_ray(tmp_path):
    spec = tiny_spec()
    with pytest.raises(Interrupt):
        train(spec, str(tmp_path), callback=InterruptAfter(128))
    state = os.path.join(ResultsLayout(str(tmp_path)).work_dir(spec.name), "state.json")
    write_json(state, {**read_json(state), "seconds": 1000.0})  # a mark that only the committed state carries
    with make_backend("ray", progress=False) as backend:
        [record] = backend.run([spec], str(tmp_path))
    assert record["seconds"] > 1000.0 and record["timesteps"] == 256


def test_bad_options_are_refused_with_clear_errors():
    with pytest.raises(ValueError, match="storage must be one of"):
        RayBackend(storage="nfs")
    with pytest.raises(ValueError, match="retries must be an int >= 0"):
        RayBackend(retries=-1)
    with pytest.raises(ValueError, match="already initialised"):
        RayBackend(num_cpus=2)
    with pytest.raises(ValueError, match="not the repository's root"):
        from experiments.jobs.runner import working_dir_runtime_env

        working_dir_runtime_env(str(ROOT / "tests"))


def test_the_command_line_selects_the_backend_and_refuses_options_of_the_other(capsys, tmp_path):
    with pytest.raises(SystemExit):
        command.main(["paper", "--backend", "local", "--address", "auto"])
    with pytest.raises(SystemExit):
        command.main(["paper", "--backend", "local", "--storage", "driver"])
    with pytest.raises(SystemExit):
        command.main(["paper", "--backend", "ray", "--address", "auto", "--processes", "4"])
    import argparse

    args = argparse.Namespace(backend="ray", address=None, processes=2, storage="driver", working_dir=str(ROOT))
    options = cli.backend_options(argparse.ArgumentParser(), args)
    assert options["num_cpus"] == 2 and options["storage"] == "driver"
    assert options["runtime_env"]["working_dir"] == str(ROOT)
    assert options["runtime_env"]["py_modules"] == [str(ROOT / "envs" / "freeflight")]
    # Every study's command line takes the same options, with the same checks.
    for name, study in STUDIES.items():
        if not study.jobs:
            continue
        required = ["--models", "DQN-X", "--baseline", "DQN-X"] if name == "comparison" else []
        capsys.readouterr()
        with pytest.raises(SystemExit):
            command.main([name, *required, "--results", str(tmp_path), "--backend", "local", "--address", "auto"])
        assert "--address is for --backend ray" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before anything was written
    # Subsets of the paper's runs are for training: a subset's table would replace the full one.
    with pytest.raises(SystemExit):
        command.main(["paper", "--models", "DQN-X", "--stages", "train,table"])
