"""Every command in the README's code blocks runs: each ``python -m`` command with ``--help`` (its options
parse), each ``make`` target as a dry run, and the Python tour on a small budget."""

from __future__ import annotations

import json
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


#: Runs each command's module as ``python -m`` does (runpy), with ``--help`` after its arguments, in one process
#: (one import of torch for all), and prints the exit code of each.
RUN_WITH_HELP = """
import contextlib, io, json, runpy, sys
codes = []
for arguments in json.loads(sys.argv[1]):
    sys.argv = [arguments[1], *arguments[2:], "--help"]
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            runpy.run_module(arguments[1], run_name="__main__", alter_sys=True)
        code = 0
    except SystemExit as done:
        code = done.code or 0
    codes.append([code, "usage:" in out.getvalue()])
print(json.dumps(codes))
"""


def test_each_python_command_parses_its_options():
    commands = [shlex.split(line)[1:] for line in COMMANDS if line.startswith("python -m ")]
    assert all(arguments[0] == "-m" for arguments in commands)
    done = subprocess.run(
        [sys.executable, "-c", RUN_WITH_HELP, json.dumps(commands)],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    codes = json.loads(done.stdout.strip().splitlines()[-1])
    assert {" ".join(c): code for c, code in zip(commands, codes, strict=True)} == {" ".join(c): [0, True] for c in commands}


@pytest.mark.parametrize("line", [c for c in COMMANDS if c.startswith("make ")])
def test_each_make_target_exists(line):
    done = subprocess.run(["make", "-n", *shlex.split(line)[1:]], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


@pytest.mark.slow
def test_the_tour_runs_on_a_small_budget(tmp_path):
    """The README's Python block, with 500 training transitions and 5 scenarios for its 50,000 and 500."""
    [tour] = [block for language, block in BLOCKS if language == "python"]
    small = re.sub(r"\blearn\(50_000\)", "learn(500)", tour)
    small = re.sub(r"paired_scenarios\(500\b", "paired_scenarios(5", small)
    assert small != tour and "50_000" not in small
    done = subprocess.run([sys.executable, "-c", small], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
