"""The reward-design study: its runs (one reward parameter changed from ours, the other studies' runs under
ours), its bad input, its sensitivity view, and the whole study on a tiny budget."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from freeflight import FreeFlightSettings

from experiments import command
from experiments.jobs.records import ResultsLayout, read_json
from experiments.jobs.runner import LocalBackend
from experiments.jobs.settings import REWARD_PARAMETERS, evaluation_env_kwargs
from experiments.jobs.specs import spec_from_dict, spec_key, spec_to_dict
from experiments.jobs.training import _same_training
from experiments.studies import STUDIES, networks, reward_design, robustness, threshold_rules
from experiments.studies.study import run
from tests.test_experiments import TINY_BUDGET, one_torch_thread, study_args  # noqa: F401 (an autouse fixture)

COMMITTED = Path(__file__).resolve().parents[1] / "results"
SAFE, DUELING = reward_design.MODELS
#: What each design changes in our training env, as the brief states it.
CHANGES = {
    "ours": {},
    "sparse": {"progress_reward": 0.0},
    "paperconflict": {"conflict_penalty": -0.5},
    "collisionx10": {"collision_penalty": -10.0},
    "goalx0.1": {"goal_reward": 0.1},
}


def _without(spec, *names):
    return {k: v for k, v in spec_to_dict(spec).items() if k not in names}


def test_each_design_changes_one_reward_parameter_of_ours_and_every_run_is_measured_on_the_envs_reward():
    specs = reward_design.study_specs([0, 1, 2, 3, 4])
    assert len(specs) == 50 and len({s.name for s in specs}) == 50
    assert [s.tags["design"] for s in specs[::10]] == list(CHANGES)
    ours = {(s.tags["model"], s.seed): s for s in specs if s.tags["design"] == "ours"}
    assert sorted(ours) == [(m, seed) for m in sorted(reward_design.MODELS) for seed in range(5)]
    for spec in specs:
        model, design = spec.tags["model"], spec.tags["design"]
        base = ours[(model, spec.seed)]
        assert spec.name == (f"{model}-seed{spec.seed}" if design == "ours" else f"{model}-{design}-seed{spec.seed}")
        changed = {k: v for k, v in spec.env_kwargs.items() if base.env_kwargs.get(k) != v}
        assert changed == CHANGES[design] and set(base.env_kwargs) <= set(spec.env_kwargs), spec.name
        # The same training otherwise: the algorithm, the rule, the policy, the budget and the validation.
        assert _without(spec, "name", "env_kwargs", "tags") == _without(base, "name", "env_kwargs", "tags")
        FreeFlightSettings.from_kwargs(**spec.env_kwargs)  # a valid env, no new parameter
        # Validation (checkpoint selection) and evaluation see the env's default reward, whatever the design.
        assert spec.validation_env_kwargs == base.validation_env_kwargs
        assert evaluation_env_kwargs(spec.env_kwargs) == evaluation_env_kwargs(base.env_kwargs)
        assert not set(spec.validation_env_kwargs) & set(REWARD_PARAMETERS)
    assert ours[(SAFE, 0)].hyperparameters["safety_threshold"] == "mean-margin:5%"
    assert ours[(DUELING, 0)].policy == "DuelingMlpPolicy" and ours[(SAFE, 0)].policy == "MlpPolicy"
    assert {s.timesteps for s in specs} == {800_000}
    # Ours as the YAML writes it, the others one parameter off; the evaluation reward is the env's.
    assert reward_design.reward_of(ours[(SAFE, 0)].env_kwargs) == {
        "goal_reward": 1.0,
        "collision_penalty": -1.0,
        "conflict_penalty": -0.1,
        "step_penalty": -0.0001,
        "progress_reward": 1.0,
    }
    assert reward_design.ENV_REWARD["conflict_penalty"] == -0.5 and reward_design.ENV_REWARD["progress_reward"] == 0.0


def test_under_ours_the_runs_are_the_other_studies_so_the_finished_ones_are_skipped():
    seeds = [0, 1, 2, 3, 4]
    ours = {s.name: s for s in reward_design.study_specs(seeds, designs=["ours"])}
    assert len(ours) == 10
    others = {
        s.name: s
        for s in [
            *threshold_rules.study_specs(seeds, ["mean-margin:5%"]),
            *networks.study_specs(seeds, "default", "dueling"),
            *robustness.study_specs(seeds),
        ]
    }
    for name, spec in ours.items():
        assert spec_key(spec) == spec_key(others[name]) and _without(spec, "tags") == _without(others[name], "tags"), name
    # The committed default-budget runs of SafeDQN-X with the default rule are recognised as finished.
    committed = [r for r in ResultsLayout(str(COMMITTED)).run_records() if r["name"] in ours]
    assert len(committed) >= 3 and all(_same_training(r, ours[r["name"]]) for r in committed)
    assert all(spec_key(ours[r["name"]]) == spec_key(spec_from_dict(r["spec"])) for r in committed)
    # Another budget is another run under the same name: it goes to its own folder.
    smoke = reward_design.study_specs([0], "smoke", ["ours"])
    assert smoke[0].timesteps == 20_000 and not _same_training(committed[0], smoke[0])
    assert study_args("reward_design", "--budget", "smoke").results == "results-smoke"
    assert study_args("reward_design").results == "results"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--designs", "dense"], "invalid choice: 'dense'"),
        (["--designs", "ours"], "invalid choice: 'ours'"),
        (["--seeds", "0", "3", "3"], "--seeds names seeds [3] more than once"),
        (["--seeds", "-1"], "TrainSpec.seed must be an int >= 0, got -1"),
        (["--scenarios", "0"], "--scenarios must be between 1 and 1000 (the paired test scenarios), got 0"),
        (["--scenarios", "1001"], "got 1001"),
        (["--reps", "0"], "--reps must be at least 1, got 0"),
        (["--budget", "paper"], "invalid choice: 'paper'"),
    ],
)
def test_bad_command_line_input_is_refused_naming_the_value(argv, message, capsys):
    with pytest.raises(SystemExit) as done:
        command.main(["reward_design", *argv, "--stages", "table"])
    assert done.value.code == 2 and message in capsys.readouterr().err


def test_a_design_must_name_one_reward_parameter_and_one_change():
    with pytest.raises(ValueError, match="'n_routes' is not a reward parameter of FreeFlight"):
        reward_design.Design("more routes", "n_routes", value=10)
    with pytest.raises(ValueError, match="needs a value or a scale for 'goal_reward', not both or neither"):
        reward_design.Design("goal", "goal_reward")
    with pytest.raises(ValueError, match="not both or neither"):
        reward_design.Design("goal", "goal_reward", value=1.0, scale=2.0)
    with pytest.raises(ValueError, match="names no reward parameter"):
        reward_design.Design("nothing", scale=2.0)
    with pytest.raises(ValueError, match=r"unknown reward designs \['dense'\]"):
        reward_design.study_specs([0], designs=["dense"])
    with pytest.raises(ValueError, match="unknown reward design 'dense'"):
        reward_design.cell_name(SAFE, "dense")
    # A scale applies to our value, the env's where the YAML sets none.
    assert reward_design.Design("x", "conflict_penalty", scale=2.0).env_kwargs({"conflict_penalty": -0.1}) == {
        "conflict_penalty": -0.2
    }
    assert reward_design.Design("x", "collision_penalty", scale=3.0).env_kwargs({}) == {"collision_penalty": -3.0}


def _comparison(per_model):
    """A compare() output with only what the sensitivity view reads: each model's seeds and per-seed rates."""
    return {
        "models": {
            model: {"seeds": [seed for seed, _, _ in rows], "per_seed": {"success_rate": [s for _, s, _ in rows],
                                                                        "collision_rate": [c for _, _, c in rows]}}
            for model, rows in per_model.items()
        }
    }  # fmt: skip


def test_the_sensitivity_view_takes_each_seeds_drop_from_ours_and_tests_safedqns_against_the_controls():
    seeds = range(5)
    ours = _comparison({SAFE: [(s, 0.9, 0.01) for s in seeds], DUELING: [(s, 0.9, 0.02) for s in seeds]})
    # SafeDQN-X loses nothing under the design; the control loses 10-50 points of success and gains collisions.
    sparse = _comparison(
        {
            SAFE: [(s, 0.9, 0.01) for s in reversed(seeds)],
            DUELING: [(s, 0.8 - 0.1 * s, 0.02 + 0.01 * (s + 1)) for s in seeds],
        }
    )
    views = reward_design.sensitivity({"ours": {"selected": ours}, "sparse": {"selected": sparse}}, reps=50)
    success = views["selected"]["sparse"]["success_rate"]
    assert success["models"][SAFE]["drops"] == pytest.approx([0.0] * 5)
    assert success["models"][DUELING]["drops"] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    assert success["models"][DUELING]["ours"] == [0.9] * 5 and success["models"][DUELING]["seeds"] == list(seeds)
    collisions = views["selected"]["sparse"]["collision_rate"]
    assert collisions["models"][DUELING]["drops"] == pytest.approx([0.01, 0.02, 0.03, 0.04, 0.05])
    for view in (success, collisions):
        assert view["p_smaller"] == pytest.approx(1 / 252) and view["p_two_sided"] == pytest.approx(2 / 252)
        assert view["probability"] == 1.0 and view["testable"] and view["runs"] == [5, 5]
    text = "\n".join(reward_design.sensitivity_markdown(views))
    assert "| sparse | success | +0.0, +0.0, +0.0, +0.0, +0.0 |" in text
    assert "+10.0, +20.0, +30.0, +40.0, +50.0" in text and "| 0.00397 | 0.00794 | yes |" in text
    # Only the seeds both designs have are paired; without ours there is no view.
    short = _comparison({SAFE: [(s, 0.8, 0.01) for s in (1, 3)], DUELING: [(s, 0.8, 0.02) for s in (0, 3, 4)]})
    paired = reward_design.sensitivity({"ours": {"last": ours}, "goalx0.1": {"last": short}}, reps=50)
    models = paired["last"]["goalx0.1"]["success_rate"]["models"]
    assert models[SAFE]["seeds"] == [1, 3] and models[DUELING]["seeds"] == [0, 3, 4]
    assert paired["last"]["goalx0.1"]["success_rate"]["runs"] == [2, 3]
    assert reward_design.sensitivity({"sparse": {"selected": sparse}}) == {}


def test_the_study_trains_evaluates_on_the_envs_reward_and_regenerates_its_markdown_from_the_json(tmp_path):
    results = str(tmp_path)
    argv = ["--results", results, "--seeds", "0", "--designs", "collisionx10", "--scenarios", "3", "--reps", "10"]
    args = study_args("reward_design", *argv, budget=TINY_BUDGET)
    with LocalBackend(processes=2, progress=False) as backend:
        written = run(STUDIES["reward_design"], args, backend)
    layout = ResultsLayout(results)
    assert written == [
        layout.output("reward_design.json"),
        layout.output("reward_design.md"),
        f"{layout.figures}/reward_design_success.png",
    ]
    runs = {r["name"]: r for r in layout.run_records()}
    assert sorted(runs) == sorted(
        [f"{SAFE}-seed0", f"{DUELING}-seed0", f"{SAFE}-collisionx10-seed0", f"{DUELING}-collisionx10-seed0"]
    )
    assert runs[f"{DUELING}-collisionx10-seed0"]["env"]["collision_penalty"] == -10.0
    output = read_json(layout.output("reward_design.json"))
    assert list(output["comparisons"]) == ["ours", "collisionx10"] and output["not_finished"] == []
    assert output["designs"]["collisionx10"]["reward"]["collision_penalty"] == -10.0
    assert output["evaluation_reward"]["collision_penalty"] == -1.0
    # Every evaluation ran in the same env: the observation of our runs, the env's default reward, 10 routes.
    envs = {str(sorted(e["spec"]["env_kwargs"].items())) for e in output["evaluations"]}
    assert len(envs) == 1 and len(output["evaluations"]) == 8
    assert {(e["design"], e["model"], e["checkpoint"]) for e in output["evaluations"]} == {
        (d, m, c) for d in ("ours", "collisionx10") for m in (SAFE, DUELING) for c in ("selected", "last")
    }
    for design in ("ours", "collisionx10"):
        for checkpoint in ("selected", "last"):
            compared = output["comparisons"][design][checkpoint]
            assert set(compared["models"]) == {SAFE, DUELING} and compared["models"][SAFE]["pooled"]["episodes"] == 3
            assert {(i["model"], i["baseline"]) for i in compared["improvements"]} == {(SAFE, DUELING)}
    for checkpoint in ("selected", "last"):
        view = output["sensitivity"][checkpoint]["collisionx10"]["success_rate"]
        assert view["runs"] == [1, 1] and len(view["models"][DUELING]["drops"]) == 1
    # The Markdown and the figure come from the saved JSON alone, and the Markdown names the command that does it.
    text = Path(layout.output("reward_design.md")).read_text()
    assert "--stages table" in text and "--designs collisionx10 --budget tiny --scenarios 3" in text
    assert "| collisionx10 | success |" in text and "| evaluation | the env's default | 1 | -1 | -0.5 | -0.0001 | 0 |" in text
    os.remove(layout.output("reward_design.md"))
    table = study_args("reward_design", *argv, "--stages", "table,figures", budget=TINY_BUDGET)
    assert run(STUDIES["reward_design"], table, None)[0] == layout.output("reward_design.md")
    assert Path(layout.output("reward_design.md")).read_text() == text
    # Run again: the finished runs are skipped, not retrained; a design not trained yet is reported as not finished.
    mtimes = {name: os.path.getmtime(layout.run_record(name)) for name in runs}
    more = study_args(
        "reward_design", *argv[:5], "collisionx10", "sparse", *argv[6:], "--stages", "evaluate", budget=TINY_BUDGET
    )
    with LocalBackend(processes=1, progress=False) as backend:
        run(STUDIES["reward_design"], more, backend)
    assert {name: os.path.getmtime(layout.run_record(name)) for name in runs} == mtimes
    output = read_json(layout.output("reward_design.json"))
    assert list(output["comparisons"]) == ["ours", "collisionx10"]
    assert output["not_finished"] == [f"{SAFE}-sparse-seed0", f"{DUELING}-sparse-seed0"]


def test_the_figure_and_the_evaluations_say_what_is_missing(tmp_path):
    from experiments.studies.study import MissingResults

    args = study_args("reward_design", "--results", str(tmp_path), "--seeds", "0", budget=TINY_BUDGET)
    with pytest.raises(MissingResults, match="holds no design whose runs have all finished"):
        next(STUDIES["reward_design"].evaluations(args, {}))
    with pytest.raises(MissingResults, match="has no reward_design.json"):
        STUDIES["reward_design"].figures(args, str(tmp_path))
