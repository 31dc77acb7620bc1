"""The package outside the checkout: a wheel (not an editable install) trains through rl-zoo3 from any folder,
with the hyperparameters it ships."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_a_wheel_installed_in_a_fresh_venv_trains_through_the_zoo_from_another_folder(tmp_path):
    pytest.importorskip("rl_zoo3")
    # Build from a copy of what the distribution holds, so that the checkout gets no build/ or egg-info.
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    for folder in ("sb3_safedqn", "envs"):
        shutil.copytree(ROOT / folder, source / folder, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
    wheels = tmp_path / "wheels"
    build = [sys.executable, "-m", "pip", "wheel", str(source), "--no-deps", "--no-build-isolation", "-w", str(wheels), "-q"]
    subprocess.run(build, check=True, capture_output=True, timeout=600)
    [wheel] = wheels.glob("sb3_safedqn-*.whl")

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True, timeout=300)
    python = venv / "bin" / "python"
    subprocess.run(
        [str(python), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    # The dependencies (torch, SB3, rl-zoo3, ...) come from this test's environment, behind the fresh venv's own
    # site-packages, so that nothing is downloaded; the wheel's sb3_safedqn and freeflight come first.
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(site, "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}  # nothing of the checkout
    where = subprocess.run(
        [str(python), "-c", "import sb3_safedqn, freeflight; print(sb3_safedqn.__file__, freeflight.__file__)"],
        cwd=elsewhere,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    assert str(ROOT) not in where and site in where
    command = [
        str(python),
        "-m",
        "sb3_safedqn.zoo",
        "train",
        "--algo",
        "safedqn",
        "--env",
        "freeflight/FreeFlight-v0",
        "--gym-packages",
        "freeflight",
        "-n",
        "2000",
        "-f",
        "logs",
        "--seed",
        "0",
        "--eval-freq",
        "-1",
        "--num-threads",
        "1",
    ]
    done = subprocess.run(command, cwd=elsewhere, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert f"Loading hyperparameters from: {Path(site) / 'sb3_safedqn' / 'hyperparams' / 'safedqn.yml'}" in done.stdout
    [model] = (elsewhere / "logs" / "safedqn").glob("freeflight-FreeFlight-v0_*/freeflight-FreeFlight-v0.zip")
    assert model.stat().st_size > 0
