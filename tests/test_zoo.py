"""rl-zoo3 with SafeDQN (``python -m sb3_safedqn.zoo``): train, enjoy, record a video, tune, and the YAML it reads."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rl_zoo3")
optuna = pytest.importorskip("optuna")

from sb3_safedqn import SafeDQN, hyperparams  # noqa: E402
from sb3_safedqn.zoo import ALGORITHMS, default_conf_file, register  # noqa: E402
from sb3_safedqn.zoo.__main__ import main  # noqa: E402
from sb3_safedqn.zoo.hyperparams_opt import (  # noqa: E402
    available_rules,
    convert_safedqn_params,
    sample_safedqn_params,
)

ROOT = Path(__file__).resolve().parents[1]
ENV = ["--env", "freeflight/FreeFlight-v0", "--gym-packages", "freeflight"]
RUN = "safedqn/freeflight-FreeFlight-v0_1"


@pytest.fixture(autouse=True)
def torch_threads():
    """rl-zoo3's --num-threads sets torch's thread count for the process: restore it for the other tests."""
    import torch as th

    threads = th.get_num_threads()
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """2,000 transitions of SafeDQN on FreeFlight through the command line, into a temporary log folder."""
    logs = tmp_path_factory.mktemp("zoo") / "logs"
    command = [sys.executable, "-m", "sb3_safedqn.zoo", "train", "--algo", "safedqn", *ENV, "-n", "2000", "-f", str(logs)]
    command += ["--seed", "0", "--num-threads", "1", "--eval-freq", "-1", "-params", "learning_starts:500"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "envs"), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert f"Loading hyperparameters from: {ROOT / 'sb3_safedqn' / 'hyperparams' / 'safedqn.yml'}" in done.stdout
    return logs


def test_training_through_the_command_line_saves_a_model_that_safedqn_loads(trained):
    model = SafeDQN.load(trained / RUN / "freeflight-FreeFlight-v0.zip", device="cpu")
    assert isinstance(model, SafeDQN) and model.num_timesteps == 2000
    # The YAML's settings, env_kwargs included, reached the model and its env.
    assert model.batch_size == 128 and model.policy.net_arch == [128, 64, 32] and model.n_envs == 16
    assert model.observation_space.low.min() < 0  # relative positions, from the YAML's env_kwargs
    config = (trained / RUN / "freeflight-FreeFlight-v0" / "config.yml").read_text()
    assert "relative_positions" in config and "conflict_penalty" in config


def test_enjoy_runs_the_trained_model_for_an_episode(trained, capsys):
    main(["enjoy", "--algo", "safedqn", *ENV, "-f", str(trained), "--no-render", "-n", "200", "--deterministic"])
    printed = capsys.readouterr().out
    # A FreeFlight episode is at most 200 decisions (1000 env steps at the action repeat of 5): one at least ended.
    episodes = re.search(r"^(\d+) Episodes$", printed, re.MULTILINE)
    assert "Episode Reward:" in printed and episodes is not None and int(episodes.group(1)) >= 1


def test_record_video_records_the_trained_model(trained):
    pytest.importorskip("moviepy")
    output = trained.parent / "videos"
    main(["record_video", "--algo", "safedqn", *ENV, "-f", str(trained), "-n", "10", "--deterministic", "-o", str(output)])
    [video] = output.glob("*.mp4")
    assert video.stat().st_size > 0


def test_optimize_tunes_safedqns_own_parameters_into_a_shared_study(tmp_path, capsys):
    storage = f"sqlite:///{tmp_path / 'study.db'}"  # an RDB URL: several machines can tune this one study
    common = ["train", "--algo", "safedqn", *ENV, "-f", str(tmp_path / "logs"), "--seed", "0", "--num-threads", "1"]
    common += ["-params", "learning_starts:200", "--storage", storage, "--study-name", "ff"]
    main(
        [
            *common,
            "-n",
            "1000",
            "-optimize",
            "--n-trials",
            "2",
            "--n-startup-trials",
            "2",
            "--n-evaluations",
            "1",
            "--eval-episodes",
            "2",
            "--no-optim-plots",
        ]
    )
    study = optuna.load_study(study_name="ff", storage=storage)
    assert len(study.trials) == 2 and all(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)
    assert all({"safety_threshold_rule", "bootstrap", "safe_exploration"} <= set(t.params) for t in study.trials)
    # Train with trial 1's values (rl-zoo3's --trial-id, which converts them back): SafeDQN gets the trial's rule.
    main([*common, "-n", "32", "--eval-freq", "-1", "--trial-id", "1"])
    expected = convert_safedqn_params(study.trials[1].params)
    [model_path] = (tmp_path / "logs" / "safedqn").glob("freeflight-FreeFlight-v0_*/freeflight-FreeFlight-v0.zip")
    model = SafeDQN.load(model_path, device="cpu")
    assert (model.safety_threshold, model.bootstrap) == (expected["safety_threshold"], expected["bootstrap"])
    assert model.safe_exploration == expected["safe_exploration"] and model.gamma == pytest.approx(expected["gamma"])
    capsys.readouterr()


def test_the_reward_adapter_entry_trains_safedqn_on_highway_env(tmp_path):
    pytest.importorskip("highway_env")
    # highway-env reports reward terms, not a safety part: SafeDQN trains only if the YAML's env_wrapper applied.
    arguments = ["train", "--algo", "safedqn", "--env", "highway-fast-v0", "--gym-packages", "highway_env", "-n", "16"]
    main([*arguments, "-f", str(tmp_path), "--seed", "0", "--eval-freq", "-1", "-params", "learning_starts:8"])
    [model_path] = (tmp_path / "safedqn").glob("highway-fast-v0_*/highway-fast-v0.zip")
    model = SafeDQN.load(model_path, device="cpu")
    assert model.num_timesteps == 16 and model.policy.net_arch == [256, 256]


def test_the_sampler_adds_safedqns_parameters_to_dqns_and_converts_them_back():
    rules = available_rules()
    assert {"mean", "median", "quantile"} <= set(rules)
    dqn = {
        "one_minus_gamma": 0.01,
        "batch_size_pow": 7,
        "learning_rate": 1e-4,
        "train_freq": 4,
        "subsample_steps": 2,
        "exploration_final_eps": 0.05,
        "exploration_fraction": 0.2,
        "target_update_interval": 1000,
        "net_arch": "small",
    }
    cases = {
        ("quantile", 0.25): "quantile:0.25",
        ("mean", None): "mean",
        ("margin", 5.0): "margin:5%",
        ("mean-margin", 12.5): "mean-margin:12.5%",
    }
    for (rule, value), threshold in cases.items():
        if rule not in rules:  # the margin rules come with a later sb3_safedqn
            continue
        params = {**dqn, "safety_threshold_rule": rule, "bootstrap": "independent", "safe_exploration": True}
        if rule == "quantile":
            params["safety_threshold_quantile"] = value
        elif value is not None:
            params["safety_threshold_margin_percent"] = value
        sampled = sample_safedqn_params(optuna.trial.FixedTrial(params), 9, 16, {"using_her_replay_buffer": False})
        assert sampled["safety_threshold"] == threshold
        assert sampled["bootstrap"] == "independent" and sampled["safe_exploration"] is True
        assert sampled["gamma"] == pytest.approx(0.99) and sampled["batch_size"] == 128
        assert sampled == convert_safedqn_params(params)  # --trial-id gives what the trial trained with
    with pytest.raises(ValueError, match="safety_threshold_rule must be one of"):
        convert_safedqn_params({**dqn, "safety_threshold_rule": "max", "bootstrap": "joint", "safe_exploration": False})


def test_safedqn_is_registered_in_rl_zoos_tables():
    import rl_zoo3
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    register()
    assert set(ALGORITHMS) <= set(rl_zoo3.ALGOS) and rl_zoo3.ALGOS["safedqn"] is SafeDQN
    assert HYPERPARAMS_SAMPLER["safedqn"] is sample_safedqn_params
    assert HYPERPARAMS_CONVERTER["safedqn"] is convert_safedqn_params


def test_train_reads_the_packages_yaml_by_default(monkeypatch, tmp_path):
    assert default_conf_file("safedqn") == ROOT / "sb3_safedqn" / "hyperparams" / "safedqn.yml"
    assert default_conf_file("dqn") == ROOT / "sb3_safedqn" / "hyperparams" / "dqn.yml"  # the DQN baseline: the same settings
    assert (ROOT / "hyperparams" / "safedqn.yml").read_text() == default_conf_file(
        "safedqn"
    ).read_text()  # the checkout's link
    assert default_conf_file("ppo") is None  # rl-zoo3's own algorithms: rl-zoo3's own files
    monkeypatch.setattr(hyperparams, "folder", lambda: tmp_path)
    with pytest.raises(FileNotFoundError, match="pass -conf/--conf-file"):
        default_conf_file("safedqn")
    with pytest.raises(SystemExit, match="usage: python -m sb3_safedqn.zoo"):
        main(["fly"])


def test_the_experiments_and_the_zoo_read_the_same_file(monkeypatch, tmp_path):
    from experiments.jobs.settings import load_settings

    changed = default_conf_file("safedqn").read_text().replace("n_timesteps: !!float 8e5", "n_timesteps: 1234", 1)
    (tmp_path / "safedqn.yml").write_text(changed)
    monkeypatch.setattr(hyperparams, "folder", lambda: tmp_path)
    assert default_conf_file("safedqn") == tmp_path / "safedqn.yml"
    assert load_settings("safedqn").n_timesteps == 1234


def test_the_help_lists_the_commands_and_points_to_rl_zoos_own(capsys):
    main(["--help"])
    text = capsys.readouterr().out
    assert all(name in text for name in ("train", "enjoy", "record_video", "plot_train")) and "COMMAND --help" in text
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "envs"), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run(
        [sys.executable, "-m", "sb3_safedqn.zoo", "--help"], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0 and "usage: python -m sb3_safedqn.zoo COMMAND" in done.stdout
