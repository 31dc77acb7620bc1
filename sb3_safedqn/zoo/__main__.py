"""``python -m sb3_safedqn.zoo COMMAND [rl-zoo3's arguments]``: rl-zoo3's commands with SafeDQN registered.

    python -m sb3_safedqn.zoo train --algo safedqn --env freeflight/FreeFlight-v0 --gym-packages freeflight
    python -m sb3_safedqn.zoo train --algo safedqn --env freeflight/FreeFlight-v0 --gym-packages freeflight \\
        -optimize --n-trials 20 --storage sqlite:///safedqn.db --study-name freeflight
    python -m sb3_safedqn.zoo enjoy --algo safedqn --env freeflight/FreeFlight-v0 --gym-packages freeflight -f logs
    python -m sb3_safedqn.zoo record_video --algo safedqn --env freeflight/FreeFlight-v0 --gym-packages freeflight -f logs

See docs/zoo.md.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import runpy
import sys
from collections.abc import Callable, Sequence
from importlib import resources

import yaml

from sb3_safedqn.zoo import ALGORITHMS, default_conf_file, register


def _train() -> None:
    from rl_zoo3.train import train  # the zoo extra's: imported when the command runs

    train()


def _enjoy() -> None:
    from rl_zoo3.enjoy import enjoy  # the zoo extra's: imported when the command runs

    enjoy()


def _script(module: str) -> Callable[[], None]:
    def run() -> None:
        # rl-zoo3 has these as scripts only: their code is under `if __name__ == "__main__"`.
        runpy.run_module(module, run_name="__main__", alter_sys=True)

    return run


def _plots(name: str) -> Callable[[], None]:
    def run() -> None:
        import rl_zoo3.plots  # the zoo extra's: imported when the command runs

        getattr(rl_zoo3.plots, name)()

    return run


COMMANDS: dict[str, Callable[[], None]] = {
    "train": _train,
    "enjoy": _enjoy,
    "record_video": _script("rl_zoo3.record_video"),
    "record_training": _script("rl_zoo3.record_training"),
    "plot_train": _plots("plot_train"),
    "plot_from_file": _plots("plot_from_file"),
    "all_plots": _plots("all_plots"),
}


HELP = f"""usage: python -m sb3_safedqn.zoo COMMAND [rl-zoo3's arguments]

rl-zoo3's commands, with {", ".join(ALGORITHMS)} added to its algorithms (--algo).

commands:
  train            train (or tune with -optimize); reads this package's hyperparameters unless -conf is given
  enjoy            run a trained agent
  record_video     record a video of a trained agent
  record_training  record a video of the training's checkpoints
  plot_train       plot the training curves
  plot_from_file   plot from a saved post-processed file
  all_plots        plot the evaluations of several runs

Each command takes rl-zoo3's own options: python -m sb3_safedqn.zoo COMMAND --help lists them.
Envs come in through --gym-packages (FreeFlight: --gym-packages freeflight). Example:

  python -m sb3_safedqn.zoo train --algo safedqn --env freeflight/FreeFlight-v0 --gym-packages freeflight -n 20000

See docs/zoo.md."""

#: The commands whose rl-zoo3 parser has ``--gym-packages``; for the others this module imports the packages itself.
_TAKE_GYM_PACKAGES = ("train", "enjoy")


def _pop_gym_packages(arguments: list[str]) -> list[str]:
    """Remove ``--gym-packages A B ...`` from ``arguments`` and return the packages."""
    if "--gym-packages" not in arguments:
        return []
    start = arguments.index("--gym-packages")
    end = start + 1
    while end < len(arguments) and not arguments[end].startswith("-"):
        end += 1
    packages = arguments[start + 1 : end]
    if not packages:
        raise SystemExit("--gym-packages needs at least one package name")
    del arguments[start:end]
    return packages


def _with_saved_env_kwargs(arguments: list[str]) -> list[str]:
    """``arguments`` for rl-zoo3's ``record_video`` with the trained run's env settings.

    ``enjoy`` builds the env with the ``env_kwargs`` of the run's saved ``config.yml`` (the YAML's);
    ``record_video`` reads only those given on the training command line (``args.yml``), so a run
    trained with the YAML's settings (FreeFlight's relative positions) would meet another env. The
    saved ones are passed as ``--env-kwargs`` unless the command line gives some.
    """
    if "--env-kwargs" in arguments:
        return arguments
    # rl-zoo3 is the zoo extra's, imported where a command needs it.
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import get_latest_run_id

    parser = argparse.ArgumentParser(add_help=False)  # record_video's options that locate the run, with its defaults
    parser.add_argument("--env", type=EnvironmentName, default="CartPole-v1")
    parser.add_argument("-f", "--folder", default="rl-trained-agents")
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--exp-id", type=int, default=0)
    known, _ = parser.parse_known_args(arguments)
    exp_id = known.exp_id or get_latest_run_id(os.path.join(known.folder, known.algo), known.env)
    log_path = os.path.join(known.folder, known.algo, f"{known.env}_{exp_id}" if exp_id > 0 else "")
    saved = {}
    for name in ("config.yml", "args.yml"):
        path = os.path.join(log_path, known.env, name)
        if os.path.isfile(path):
            with open(path) as f:
                saved[name] = yaml.load(f, Loader=yaml.UnsafeLoader) or {}  # rl-zoo3 writes and reads them so
    if saved.get("args.yml", {}).get("env_kwargs") is not None or not saved.get("config.yml", {}).get("env_kwargs"):
        return arguments  # record_video finds them itself, or there are none
    return [*arguments, "--env-kwargs", *(f"{key}:{value!r}" for key, value in saved["config.yml"]["env_kwargs"].items())]


def _option(arguments: Sequence[str], *names: str) -> str | None:
    """The value of an option given as ``--name value`` or ``--name=value``, if given."""
    for i, argument in enumerate(arguments):
        for name in names:
            if argument == name and i + 1 < len(arguments):
                return arguments[i + 1]
            if argument.startswith(name + "="):
                return argument[len(name) + 1 :]
    return None


def main(argv: Sequence[str] | None = None) -> None:
    """Run rl-zoo3's ``COMMAND`` on ``argv`` (default: the command line) with SafeDQN registered.

    ``train`` reads :func:`~sb3_safedqn.zoo.default_conf_file` unless ``-conf``/``--conf-file`` is given.
    Every command takes ``--gym-packages`` (rl-zoo3's ``record_video`` and ``record_training`` do not:
    this function imports the packages for them).
    """
    arguments = list(sys.argv[1:] if argv is None else argv)
    if arguments and arguments[0] in ("-h", "--help"):
        print(HELP)
        return
    if not arguments or arguments[0] not in COMMANDS:
        given = repr(arguments[0]) if arguments else "nothing"
        raise SystemExit(f"usage: python -m sb3_safedqn.zoo {{{','.join(COMMANDS)}}} [rl-zoo3's arguments]; got {given}")
    command, arguments = arguments[0], arguments[1:]
    register()
    if command not in _TAKE_GYM_PACKAGES:
        for package in _pop_gym_packages(arguments):
            importlib.import_module(package)  # registers its envs, as rl-zoo3's --gym-packages does
    with contextlib.ExitStack() as stack:
        if command == "train" and _option(arguments, "-conf", "--conf-file") is None:
            conf_file = default_conf_file(_option(arguments, "--algo") or "ppo")  # rl-zoo3's default algorithm
            if conf_file is not None:  # a file on disk for rl-zoo3, also where the package is zipped
                arguments += ["--conf-file", str(stack.enter_context(resources.as_file(conf_file)))]
        if command == "record_video":
            arguments = _with_saved_env_kwargs(arguments)
        saved = sys.argv
        sys.argv = [f"sb3_safedqn.zoo {command}", *arguments]
        try:
            COMMANDS[command]()
        finally:
            sys.argv = saved


if __name__ == "__main__":
    main()
