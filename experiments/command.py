"""The one command line of every study: ``python -m experiments <study> [options]``.

Every study takes ``--results`` (the results folder), ``--stages`` (``train``, ``evaluate``,
``table``, ``figures``: the ones it has; ``--tables-only`` and ``--figures-only`` are ``--stages
table`` and ``--stages figures``), ``--seeds`` where it trains or picks seeds, and, where it runs
jobs, the backend's options (docs/scaling.md). ``python -m experiments <study> --help`` says what
the study does and its own options. Each study also answers to ``python -m experiments.<study>``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence

from experiments.jobs.cli import add_backend_arguments, backend_from_arguments, parse_stages
from experiments.jobs.runner import JobsFailed
from experiments.studies import STUDIES
from experiments.studies.study import STAGES, MissingResults, Study, run

PROG = "python -m experiments"


def study_parser(study: Study, prog: str) -> argparse.ArgumentParser:
    """The command line of one study."""
    parser = argparse.ArgumentParser(
        prog=prog, description=study.__doc__, epilog=study.epilog(), formatter_class=argparse.RawDescriptionHelpFormatter
    )
    if isinstance(study.results, str):
        parser.add_argument("--results", default=None, metavar="DIR", help=f"the results folder (default: {study.results})")
    else:
        parser.add_argument(
            "--results",
            nargs="+",
            default=None,
            metavar="DIR",
            help=f"the results folders; the outputs go to the first (default: {' '.join(study.results)})",
        )
    parser.add_argument(
        "--stages",
        default=",".join(study.stages),
        help=f"comma-separated, from {','.join(study.stages)} (default: all, in that order)",
    )
    if "table" in study.stages:
        parser.add_argument("--tables-only", action="store_true", help="--stages table: the Markdown from the saved JSON")
    if "figures" in study.stages:
        parser.add_argument("--figures-only", action="store_true", help="--stages figures: the figures from the saved results")
    if study.seeds is not None:
        default = " ".join(map(str, study.seeds)) if study.seeds else "the budget's"
        parser.add_argument(
            "--seeds", type=int, nargs="+", default=list(study.seeds) or None, help=f"the runs' seeds (default: {default})"
        )
    if study.jobs:
        add_backend_arguments(parser)
    study.add_arguments(parser)
    return parser


def parse(study: Study, argv: Sequence[str], prog: str) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    """The study's options from ``argv``, checked, with the stages as a list and the results folder filled in."""
    parser = study_parser(study, prog)
    args = parser.parse_args(list(argv))
    #: The command line as typed (a report may name it).
    args.command = " ".join([prog, *argv])
    shortcuts = [
        stage for stage, flag in (("table", "tables_only"), ("figures", "figures_only")) if getattr(args, flag, False)
    ]
    if len(shortcuts) > 1:
        parser.error("--tables-only and --figures-only exclude each other")
    args.stages = shortcuts or parse_stages(parser, args.stages, study.stages)
    args.stages = [stage for stage in STAGES if stage in args.stages]
    if args.results is None:
        args.results = study.default_results(args)
    if not isinstance(study.results, str):
        args.folders, args.results = list(args.results), args.results[0]
    study.check(parser, args)
    return parser, args


def usage() -> str:
    width = max(map(len, STUDIES))
    lines = [f"usage: {PROG} STUDY [options]   ({PROG} STUDY --help for a study's options)", "", "studies:"]
    lines += [f"  {name:<{width}}  {study.summary()}" for name, study in STUDIES.items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None, prog: str = PROG) -> None:
    """Run ``python -m experiments STUDY [options]`` on ``argv`` (default: the command line)."""
    arguments = list(sys.argv[1:] if argv is None else argv)
    if prog == PROG:
        if not arguments or arguments[0] in ("-h", "--help"):
            print(usage())
            raise SystemExit(0 if arguments else 2)
        name, arguments = arguments[0], arguments[1:]
        if name not in STUDIES:
            raise SystemExit(f"{PROG}: unknown study {name!r}; choose from {', '.join(STUDIES)}")
        prog = f"{PROG} {name}"
    else:
        name = prog.removeprefix(f"{PROG}.")
    study = STUDIES[name]
    parser, args = parse(study, arguments, prog)
    started = time.time()
    try:
        if study.jobs and set(args.stages) & {"train", "evaluate"}:
            with backend_from_arguments(parser, args) as backend:
                written = run(study, args, backend)
            cpu = f" (the jobs: {backend.job_cpu_seconds / 3600:.2f} CPU-hours)"
        else:
            written, cpu = run(study, args, None), ""
    except JobsFailed as failed:
        log = os.path.join(str(args.results), "failed_jobs.log")
        os.makedirs(str(args.results), exist_ok=True)
        with open(log, "w") as f:
            f.write(str(failed))
        lines = [f"{prog}: {line}" for line in failed.summary()]
        raise SystemExit("\n".join([*lines, f"{prog}: the other jobs finished; every traceback is in {log}"])) from None
    except MissingResults as missing:
        raise SystemExit(f"{prog}: {missing}") from None
    print(f"done in {(time.time() - started) / 60:.1f} min{cpu}; wrote {len(written)} files:")
    for path in written:
        print(f"  {path}")


def alias(name: str) -> None:
    """``python -m experiments.<name>``: the study's command under the module name the results cite."""
    main(prog=f"{PROG}.{name}")
