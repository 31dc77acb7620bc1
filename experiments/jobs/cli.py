"""The backend options every study's command line shares: ``--backend``, ``--processes``, ``--address``,
``--storage`` and ``--working-dir``, and the backend they choose (docs/scaling.md)."""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from typing import Any

from experiments.jobs.runner import BACKENDS, STORAGES, Backend, make_backend, working_dir_runtime_env


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the backend options to a study's parser."""
    parser.add_argument("--backend", choices=sorted(BACKENDS), default="local", help="how jobs run (default: local)")
    parser.add_argument(
        "--processes",
        type=int,
        default=None,
        help="worker processes of the local backend, or CPUs of a local Ray that --backend ray starts (default: all cores)",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="ray backend: the cluster to join, 'auto' or 'ray://host:port' (default: start a local Ray)",
    )
    parser.add_argument(
        "--storage",
        choices=STORAGES,
        default="shared",
        help="ray backend: workers write to --results, the same path on every node (shared), or send their files "
        "back to this driver through Ray's object store (driver)",
    )
    parser.add_argument(
        "--working-dir",
        default=None,
        help="ray backend: send this checkout (the repository's root) to the workers, for nodes that lack it",
    )


def backend_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict[str, Any]:
    """The chosen backend's options from the command line; an option of the other backend is an error."""
    if args.backend == "local":
        given = [flag for flag, value in (("--address", args.address), ("--working-dir", args.working_dir)) if value]
        if given or args.storage != "shared":
            parser.error(f"{', '.join(given) or '--storage'} is for --backend ray")
        return {"processes": (os.cpu_count() or 1) if args.processes is None else args.processes}
    if args.address is not None and args.processes is not None:
        parser.error("--processes sets the CPUs of a local Ray; a cluster (--address) has its own")
    runtime_env = None if args.working_dir is None else working_dir_runtime_env(args.working_dir)
    return {"address": args.address, "num_cpus": args.processes, "storage": args.storage, "runtime_env": runtime_env}


def parse_stages(parser: argparse.ArgumentParser, text: str, allowed: Sequence[str]) -> list[str]:
    """A study's ``--stages`` (comma-separated), each one of ``allowed``; anything else is a command-line error."""
    stages = [stage.strip() for stage in text.split(",") if stage.strip()]
    unknown = sorted(set(stages) - set(allowed))
    if unknown:
        parser.error(f"unknown stages {unknown}; choose from {','.join(allowed)}")
    return stages


def backend_from_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Backend:
    """The backend the command line chose (a context manager: ``with backend_from_arguments(...) as backend``)."""
    return make_backend(args.backend, **backend_options(parser, args))
