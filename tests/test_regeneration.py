"""Every committed Markdown and figure under results/ regenerates byte for byte from the committed data,
with the command its study's table and figures stages run (no job, no training).

The JSON files are the evaluate stage's outputs: they regenerate from the evaluations, which the
evaluation caches hold where the studies ran (``cache/`` is not committed). What keeps them valid is
that the specs' digests, the caches' keys, stay as they were: tests/test_experiments.py checks
those of the committed run records. ``--stages table,figures`` reads only the JSON and the run records.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import command

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "results"

#: (committed files, the command that regenerates them from the committed data), run from a folder
#: that holds a copy of results/ (the Markdown names the folders as the command gives them).
PAPER_SETTINGS = {
    "paper_settings_seed0": "--seeds 0 --changes relative shaping conflict plain lr --without shaping",
    "leave_one_out": "--seeds 0 1 --changes --without shaping conflict plain",
    "leave_one_out_seed0": "--seeds 0 --changes --without relative shaping conflict plain lr",
}
COMPARISONS = {
    "paper_budget_10": "--models DQN-10 SafeDQN-10 --baseline DQN-10",
    "paper_budget_5": "--models DQN-5 SafeDQN-5 DQN-X SafeDQN-X --baseline DQN-5 --routes 5",
    "paper_budget_x": "--models DQN-X SafeDQN-X --baseline DQN-X",
    "paper_budget_x_fgsm0.03": "--models DQN-X SafeDQN-X --baseline DQN-X --attack-epsilon 0.03 --perturbation fgsm",
    "paper_budget_x_pgd0.03": "--models DQN-X SafeDQN-X --baseline DQN-X --attack-epsilon 0.03 --perturbation pgd",
    "paper_budget_x_routes20": "--models DQN-X SafeDQN-X --baseline DQN-X --routes 20",
    "paper_budget_x_routes25": "--models DQN-X SafeDQN-X --baseline DQN-X --routes 25",
    "without_conflict": "--models DQN-X-without-conflict SafeDQN-X-without-conflict --baseline DQN-X-without-conflict",
    "without_shaping": "--models DQN-X-without-shaping SafeDQN-X-without-shaping --baseline DQN-X-without-shaping",
}
X_AND_WITHOUT_SHAPING = "DQN-X SafeDQN-X DQN-X-without-shaping SafeDQN-X-without-shaping"
TABLES = [
    # rliable's probability of improvement, 2000 resamples for every piece of evidence: slow.
    pytest.param(["analysis.md"], "analysis --results results", marks=pytest.mark.slow),
    (["attack_labels.md"], "attack_labels --results results --tables-only"),
    (["multi_agent.md"], "multi_agent --report results --tables-only"),
    (["multi_agent_scaling.md"], "multi_agent_scaling --report results --tables-only"),
    (["path_length.md"], "path_length --results results --tables-only"),
    (["path_length_repeat2.md"], "path_length --results results --action-repeat 2 --tables-only"),
    (["residual.md"], "networks --variant residual --seeds 0 1 --results results --tables-only"),
    (["robustness.md"], "robustness --results results --tables-only"),
    (["table1.md"], "paper --results results --tables-only"),
    (["threshold_rules.md"], "threshold_rules --rules mean mean-margin:5% --results results --tables-only"),
    (["paper/dueling.md"], "networks --variant dueling --seeds 0 1 2 --budget paper --results results/paper --tables-only"),
    (["paper/path_length.md"], f"path_length --results results/paper --models {X_AND_WITHOUT_SHAPING} --tables-only"),
    (["paper/table1.md"], "paper --results results/paper --budget paper --tables-only"),
    (["paper/table1.last.md"], "paper --results results/paper --budget paper --checkpoint last --tables-only"),
    (["paper/safety_head.md"], "safety_head --results results/paper --stages table"),
    *(
        ([f"paper/{name}.md"], f"paper_settings {options} --name {name} --results results/paper --tables-only")
        for name, options in PAPER_SETTINGS.items()
    ),
    *(
        ([f"paper/{name}.md"], f"comparison --results results/paper {options} --name {name} --tables-only")
        for name, options in COMPARISONS.items()
    ),
]
PAPER_FIGURES = ["fig4_routes", "training_curves_k", "attack_epsilon", "attack_frequency", "st_vs_uniform"]
PAPER_FIGURES += ["st_all_models", "heatmaps", "robustness_epsilon", "attack_labels"]
FIGURES = [
    ([f"figures/{name}.png" for name in PAPER_FIGURES], "paper --results results --figures-only"),
    (["multi_agent_scaling/figures/multi_agent_scaling.png"], "multi_agent_scaling --report results --figures-only"),
    (
        ["paper/figures/heatmaps.png", "paper/figures/training_curves_k.png"],
        "paper --results results/paper --budget paper --figures-only",
    ),
]
#: The learning curves draw rliable's bootstrap interval at every point: slow.
CURVES = [
    (["paper/figures/safety_head_curves.png"], "safety_head --results results/paper --stages figures"),
    (["paper/figures/paper_settings_curves.png"], "paper_settings --results results/paper --figures-only"),
    *(
        (
            [f"paper/figures/{name}_curves.png"],
            f"paper_settings {options} --name {name} --results results/paper --figures-only",
        )
        for name, options in PAPER_SETTINGS.items()
    ),
    *(
        (
            [f"paper/figures/{name}_curves.png"],
            f"comparison --results results/paper {COMPARISONS[name]} --name {name} --figures-only",
        )
        for name in ("paper_budget_10", "paper_budget_x", "without_conflict", "without_shaping")
    ),
]
FIGURES += [pytest.param(*case, marks=pytest.mark.slow) for case in CURVES]
#: Committed outputs that no command regenerates, and why.
NOT_REGENERATED = {
    "paper/paper_settings.md": "written by an earlier version of the study, whose line naming the regenerating command "
    "gave no options; its numbers are those of paper_settings.json",
    "multi_agent/figures/multi_agent_scenario.png": "drawn from the checkpoint before the env's frames had a legend; the "
    "figure is now drawn from multi_agent_scenario.json, which the multi-agent study's evaluate stage writes",
}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def copy(tmp_path_factory) -> Path:
    """A folder holding a copy of results/ without the checkpoints: no model can run, only saved data is read."""
    folder = tmp_path_factory.mktemp("regenerate")
    shutil.copytree(COMMITTED, folder / "results", ignore=shutil.ignore_patterns("*.zip", "cache"))
    return folder


def regenerate(copy: Path, files: list[str], line: str, monkeypatch) -> None:
    for name in files:
        (copy / "results" / name).unlink()
    monkeypatch.chdir(copy)
    command.main(shlex.split(line))


def _ids(cases: list) -> list[str]:
    return [(case.values if hasattr(case, "values") else case)[0][0] for case in cases]


@pytest.mark.parametrize(("files", "line"), TABLES, ids=_ids(TABLES))
def test_the_markdown_regenerates_from_the_committed_json(copy, files, line, monkeypatch):
    regenerate(copy, files, line, monkeypatch)
    for name in files:
        assert (copy / "results" / name).read_bytes() == (COMMITTED / name).read_bytes(), name


@pytest.mark.parametrize(("files", "line"), FIGURES, ids=_ids(FIGURES))
def test_the_figures_redraw_from_the_committed_results(copy, files, line, monkeypatch):
    import matplotlib

    monkeypatch.setitem(matplotlib.rcParams, "lines.linewidth", 7.0)  # a user's matplotlibrc must not matter
    regenerate(copy, files, line, monkeypatch)
    for name in files:
        assert sha256(copy / "results" / name) == sha256(COMMITTED / name), name


def test_every_committed_markdown_and_figure_is_regenerated_or_says_why_not():
    committed = subprocess.run(["git", "ls-files", "results"], cwd=ROOT, capture_output=True, text=True, check=True)
    outputs = {line.removeprefix("results/") for line in committed.stdout.split() if line.endswith((".md", ".png"))}
    covered = {name for case in TABLES + FIGURES for name in (case.values if hasattr(case, "values") else case)[0]}
    assert outputs - covered == set(NOT_REGENERATED)
    assert not covered - outputs


def test_the_table_stage_without_its_json_names_the_folder_and_the_file(tmp_path, capsys):
    with pytest.raises(SystemExit, match=f"{tmp_path} has no threshold_rules.json"):
        command.main(["threshold_rules", "--results", str(tmp_path), "--tables-only"])
    with pytest.raises(SystemExit, match=f"{tmp_path} holds none of the saved results the paper's figures are drawn from"):
        command.main(["paper", "--results", str(tmp_path), "--figures-only"])
    # As the command line gives it: a non-zero exit and one line naming the folder.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "envs"), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run(
        [sys.executable, "-m", "experiments.paper", "--figures-only", "--results", str(tmp_path)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert done.returncode != 0 and str(tmp_path) in done.stderr and "Traceback" not in done.stderr
