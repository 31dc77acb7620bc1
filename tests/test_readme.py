"""Every command in the README's code blocks runs: each ``python -m`` command with ``--help`` (its options
parse), each ``make`` target as a dry run, and the Python tour on a small budget."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```(\w+)\n(.*?)```", README, flags=re.DOTALL)
COMMANDS = [
    line.split("#")[0].strip()
    for language, block in BLOCKS
    if language == "bash"
    for line in block.splitlines()
    if line.split("#")[0].strip()
]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "envs"), os.environ.get("PYTHONPATH", "")])}


def test_the_readme_has_commands_of_known_kinds():
    assert any(c.startswith("make ") for c in COMMANDS) and any(c.startswith("python -m ") for c in COMMANDS)
    assert [c for c in COMMANDS if not c.startswith(("make ", "python -m "))] == []


@pytest.mark.parametrize("line", [c for c in COMMANDS if c.startswith("python -m ")])
def test_each_python_command_parses_its_options(line):
    arguments = shlex.split(line)[1:]
    done = subprocess.run(
        [sys.executable, *arguments, "--help"], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "usage:" in done.stdout


@pytest.mark.parametrize("line", [c for c in COMMANDS if c.startswith("make ")])
def test_each_make_target_exists(line):
    done = subprocess.run(["make", "-n", *shlex.split(line)[1:]], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def test_the_tour_runs_on_a_small_budget(tmp_path):
    """The README's Python block, with 500 training transitions and 5 scenarios for its 50,000 and 500."""
    [tour] = [block for language, block in BLOCKS if language == "python"]
    small = re.sub(r"\blearn\(50_000\)", "learn(500)", tour)
    small = re.sub(r"paired_scenarios\(500\b", "paired_scenarios(5", small)
    assert small != tour and "50_000" not in small
    done = subprocess.run([sys.executable, "-c", small], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
