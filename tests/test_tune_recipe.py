"""The recipe search (benchmarks/tune_recipe.py), the named recipes of the hyperparameter YAML and the demo's --recipe."""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

optuna = pytest.importorskip("optuna")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))  # the benchmarks import each other as scripts do

import tune_recipe  # noqa: E402
from _timing import parse_changes  # noqa: E402
from gymnasium.envs.registration import parse_env_id  # noqa: E402
from gymnasium.error import Error as GymnasiumError  # noqa: E402
from time_to_quality import MAX_COLLISIONS, MIN_SUCCESS, build  # noqa: E402

from experiments.jobs.settings import DEFAULT_RECIPE, ENV_ID, load_settings, recipe_key, recipes  # noqa: E402

#: A search small enough for the test suite: 1,024 transitions, evaluated twice on 2 scenarios.
TINY = ["--budget", "1024", "--every", "512", "--validation-scenarios", "2", "--n-trials", "1"]
#: A hyperparameter file with a second FreeFlight recipe that takes the first's values through YAML's merge key.
TWO_RECIPES = """\
freeflight/FreeFlight-v0: &freeflight
  n_timesteps: 800000
  policy: MlpPolicy
  n_envs: 16
  env_kwargs: {relative_positions: true, progress_reward: 1.0}
  learning_rate: 0.0003
  train_freq: 1
freeflight/FreeFlight-v0@quick:
  <<: *freeflight
  n_timesteps: 1000
  n_envs: 8
  learning_rate: 0.001
"""


def load_demo():
    spec = importlib.util.spec_from_file_location("demo_under_test", ROOT / "examples" / "train_safedqn_freeflight.py")
    demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(demo)  # defines main() and parse_args(); trains nothing
    return demo


# ----------------------------------------------------------------------------- the search
def test_the_search_stores_its_trials_resumes_and_prints_a_set_line_time_to_quality_reads(tmp_path, capsys):
    storage = ["--storage", f"sqlite:///{tmp_path / 'tune.db'}", "--study-name", "tiny"]
    tune_recipe.main([*TINY, *storage])
    tune_recipe.main([*TINY, *storage, "--load-if-exists"])
    study = optuna.load_study(study_name="tiny", storage=storage[1])
    trials = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    assert [t.number for t in trials] == [0, 1]
    # A new study measures the experiments' settings first; the resumed one drew another recipe.
    assert trials[0].params == tune_recipe.baseline()
    assert trials[1].params != trials[0].params
    assert [t.user_attrs["model_seed"] for t in trials] == [0, 1]
    assert study.user_attrs["protocol"]["budget"] == 1024
    assert all(t.user_attrs["transitions"] == 1024 and t.user_attrs["cpu_s"] > 0 for t in trials)
    # The printed --set line is the best trial's changes, as time_to_quality.py reads them.
    lines = capsys.readouterr().out.splitlines()
    set_line = lines[max(i for i, line in enumerate(lines) if line.startswith("best: trial")) + 1]  # the resumed run's
    assert set_line.startswith("--set ")
    assert parse_changes(set_line.split()[1:]) == study.best_trial.user_attrs["changes"]
    assert any(
        line.strip().startswith("python benchmarks/time_to_quality.py") and "--max-timesteps 1024" in line for line in lines
    )


def test_a_run_of_no_trials_creates_the_study_and_a_resumed_one_keeps_its_protocol(tmp_path, capsys):
    storage = f"sqlite:///{tmp_path / 'tune.db'}"
    tune_recipe.main([*TINY[:-1], "0", "--storage", storage, "--study-name", "tiny"])
    assert "no trial has completed yet" in capsys.readouterr().out
    study = optuna.load_study(study_name="tiny", storage=storage)
    assert len(study.get_trials(states=(optuna.trial.TrialState.WAITING,))) == 1  # the experiments' settings
    protocol = study.user_attrs["protocol"]
    assert protocol == {"budget": 1024, "every": 512, "validation_scenarios": 2, "knobs": sorted(tune_recipe.KNOBS)}
    assert tune_recipe.open_study(storage, "tiny", 1, 512, protocol, load_if_exists=True).user_attrs["protocol"] == protocol
    with pytest.raises(ValueError, match="would not compare"):
        tune_recipe.open_study(storage, "tiny", 0, 512, {**protocol, "budget": 2048}, load_if_exists=True)
    with pytest.raises(ValueError, match="'budget': 1024"):
        tune_recipe.main(["--budget", "2048", *TINY[2:], "--storage", storage, "--study-name", "tiny", "--load-if-exists"])


def test_a_trial_whose_process_died_is_failed_and_run_again_when_the_study_is_resumed(tmp_path, monkeypatch):
    storage = f"sqlite:///{tmp_path / 'tune.db'}"
    tune_recipe.main([*TINY[:-1], "0", "--storage", storage, "--study-name", "tiny"])
    monkeypatch.setattr(tune_recipe, "HEARTBEAT_GRACE_S", 1)
    # The queued first trial starts, beats once, and its process dies: no result, no more beats.
    rdb = optuna.storages.RDBStorage(storage, heartbeat_interval=60, grace_period=1)
    dead = optuna.Study(study_name="tiny", storage=rdb).ask()
    tune_recipe.suggest(dead, tune_recipe.KNOBS)
    rdb.record_heartbeat(dead._trial_id)
    time.sleep(2.5)  # the SQLite clock counts whole seconds
    tune_recipe.main([*TINY, "--storage", storage, "--study-name", "tiny", "--load-if-exists"])
    trials = optuna.load_study(study_name="tiny", storage=storage).get_trials()
    assert trials[0].state == optuna.trial.TrialState.FAIL
    assert trials[1].state == optuna.trial.TrialState.COMPLETE and trials[1].params == trials[0].params
    assert not [t for t in trials if t.state == optuna.trial.TrialState.RUNNING]


def test_the_knobs_become_the_models_arguments():
    settings = load_settings("safedqn")
    values = tune_recipe.baseline()
    changes = tune_recipe.recipe_changes(values)
    # The experiments' settings are the baseline: its changes change nothing but spell SafeDQN's default n_steps.
    assert {key: value for key, value in changes.items() if key != "n_envs"} == {
        **{key: settings.hyperparameters[key] for key in changes if key in settings.hyperparameters},
        "n_steps": 1,
    }
    assert changes["n_envs"] == settings.n_envs
    # Transitions per gradient step: more envs than that take several gradient steps per env step, fewer wait.
    wide = tune_recipe.recipe_changes({**values, "n_envs": 32, "transitions_per_gradient_step": 4})
    assert (wide["train_freq"], wide["gradient_steps"]) == (1, 8)
    narrow = tune_recipe.recipe_changes({**values, "n_envs": 4, "transitions_per_gradient_step": 32})
    assert (narrow["train_freq"], narrow["gradient_steps"]) == (8, 1)
    with pytest.raises(ValueError, match="transitions_per_gradient_step 3 and n_envs 16"):
        tune_recipe.recipe_changes({**values, "transitions_per_gradient_step": 3})
    # The baseline lies inside the search space, so a new study can measure it as its first trial.
    assert values["batch_size"] in tune_recipe.BATCH_SIZES and values["n_envs"] in tune_recipe.N_ENVS
    assert values["transitions_per_gradient_step"] in tune_recipe.TRANSITIONS_PER_GRADIENT_STEP
    assert values["target_update_interval"] in tune_recipe.TARGET_UPDATE_INTERVALS
    assert values["learning_starts"] in tune_recipe.LEARNING_STARTS
    assert tune_recipe.LEARNING_RATE[0] <= values["learning_rate"] <= tune_recipe.LEARNING_RATE[1]
    # time_to_quality builds the recipe's envs: n_envs is the VecEnv's size, not a constructor argument.
    model = build("SafeDQN-X", 0, {**changes, "n_envs": 4})
    assert model.n_envs == 4
    assert model.gradient_steps == changes["gradient_steps"]
    with pytest.raises(ValueError, match="n_envs .* got 0"):
        build("SafeDQN-X", 0, {"n_envs": 0})


def test_an_unmet_trial_scores_its_cpu_time_more_the_further_it_is_from_the_quality():
    met = SimpleNamespace(collision_rate=MAX_COLLISIONS, success_rate=MIN_SUCCESS)
    assert tune_recipe.score(10.0, met) == 10.0
    one_point_short = SimpleNamespace(collision_rate=MAX_COLLISIONS, success_rate=MIN_SUCCESS - tune_recipe.SHORTFALL_UNIT)
    assert tune_recipe.score(10.0, one_point_short) == pytest.approx(20.0)
    both = SimpleNamespace(collision_rate=MAX_COLLISIONS + 0.02, success_rate=MIN_SUCCESS - 0.01)
    assert tune_recipe.shortfall(both) == pytest.approx(0.03)


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--budget", "-5"], "--budget must be a positive multiple of --every (40000), got -5"),
        (["--knobs", "colour"], "invalid choice: 'colour'"),
        (["--every", "1000"], "--every must be a positive multiple of every n_envs searched (4, 8, 16, 32), got 1000"),
        (["--validation-scenarios", "0"], "--validation-scenarios must be at least 1, got 0"),
        (["--load-if-exists"], "--load-if-exists needs --storage"),
    ],
)
def test_the_search_refuses_bad_input(arguments, message, capsys):
    with pytest.raises(SystemExit):
        tune_recipe.main(arguments)
    assert message in capsys.readouterr().err


# ----------------------------------------------------------------------------- named recipes
def test_a_named_recipe_is_an_entry_rl_zoo3_never_reads(tmp_path):
    file = tmp_path / "safedqn.yml"
    file.write_text(TWO_RECIPES)
    assert recipes(path=file) == [DEFAULT_RECIPE, "quick"]
    quick = load_settings(path=file, recipe="quick")
    default = load_settings(path=file)
    assert (quick.recipe, quick.env_id, quick.n_timesteps, quick.n_envs) == ("quick", ENV_ID, 1000, 8)
    assert quick.hyperparameters == {**default.hyperparameters, "learning_rate": 0.001}
    assert quick.env_kwargs == default.env_kwargs
    # rl-zoo3 looks up the env id's key (or "default"): a recipe's key is neither, and no env id can be it.
    assert recipe_key(ENV_ID, DEFAULT_RECIPE) == ENV_ID
    with pytest.raises(GymnasiumError):
        parse_env_id(recipe_key(ENV_ID, "quick"))
    with pytest.raises(ValueError, match="no recipe 'slow' .*'default', 'quick'"):
        load_settings(path=file, recipe="slow")
    with pytest.raises(ValueError, match="recipe name must be .* got 'a@b'"):
        load_settings(path=file, recipe="a@b")
    assert recipes()[0] == DEFAULT_RECIPE  # the package's file: the experiments' settings first


def test_the_demo_trains_with_a_named_recipe(tmp_path, capsys):
    demo = load_demo()
    args, settings = demo.parse_args([])
    assert settings == demo.SETTINGS
    assert args.timesteps == demo.DEMO_TIMESTEPS
    file = tmp_path / "safedqn.yml"
    file.write_text(TWO_RECIPES)
    args, settings = demo.parse_args(["--hyperparams", str(file), "--recipe", "quick"])
    assert settings == load_settings(path=file, recipe="quick")
    assert args.timesteps == 1000  # the recipe's budget, that of its schedules
    assert demo.parse_args(["--hyperparams", str(file), "--recipe", "quick", "--timesteps", "64"])[0].timesteps == 64
    with pytest.raises(SystemExit):
        demo.parse_args(["--hyperparams", str(file), "--recipe", "slow"])
    assert "--recipe slow" in (err := capsys.readouterr().err) and "['default', 'quick']" in err
    with pytest.raises(SystemExit):
        demo.parse_args(["--timesteps", "0"])
    assert "--timesteps must be at least 1, got 0" in capsys.readouterr().err
