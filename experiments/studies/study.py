"""The one study interface, and the one :func:`run` that applies its stages.

A study declares its options and three things: its training specs, its evaluation specs (in
phases: a later phase may depend on an earlier one's records, as a strategically-timed attack's
beta depends on the probe), and a pure :meth:`Study.report` of the records. :func:`run` applies the
stages that ``--stages`` names, in this order:

- ``train``: every training spec on the backend (finished runs are skipped, interrupted ones resume);
- ``evaluate``: the evaluation phases on the backend (finished evaluations come from the cache), then
  :meth:`Study.measure` (small model runs in this process: the heat maps' states, the path lengths),
  and the report's JSON;
- ``table``: the Markdown, from the saved JSON alone (:meth:`Study.tables`);
- ``figures``: the figures, from the saved results alone (:meth:`Study.figures`).

So ``--stages table,figures`` redraws a study's Markdown and figures from what it saved, and the
whole study is a function of its options and the results folder.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Generator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from experiments.jobs.records import ResultsLayout, read_json, write_json
from experiments.jobs.runner import Backend
from experiments.jobs.specs import EvalSpec, TrainSpec

#: Every stage, in the order :func:`run` applies them.
STAGES = ("train", "evaluate", "table", "figures")


@dataclass(frozen=True)
class Phase:
    """A batch of evaluation jobs that the backend runs together.

    :param label: what the progress bar calls it.
    :param specs: the jobs.
    :param key: what the phase measures, for the report (a record of the study's own; None: the label says it).
    """

    label: str
    specs: Sequence[EvalSpec]
    key: Any = None


#: A study's evaluations: it yields phases and is sent each phase's records back, in the specs' order.
Plan = Generator[Phase, list[dict[str, Any]], None]


@dataclass(frozen=True)
class Evidence:
    """What a report is computed from.

    :param runs: every finished run record of the results folder, by name.
    :param phases: each evaluation phase and its records, in the order the phases ran.
    :param existing: the study's JSON outputs already in its output folder (file name -> data), for a
        report that keeps what other runs of the study wrote (Table 1's other budgets).
    """

    runs: Mapping[str, dict[str, Any]]
    phases: Sequence[tuple[Phase, list[dict[str, Any]]]]
    existing: Mapping[str, Any]

    @property
    def evaluations(self) -> list[dict[str, Any]]:
        """Every evaluation record, in the order of the phases and their specs."""
        return [record for _, records in self.phases for record in records]

    def phase(self, label: str) -> list[dict[str, Any]]:
        """The records of the phases with this label."""
        return [record for phase, records in self.phases if phase.label == label for record in records]


class Study:
    """A study: its options, its training and evaluation specs, and its report (see the module docstring).

    The class docstring of a study is its ``--help`` text.
    """

    #: The name on the command line (``python -m experiments <name>``).
    name: ClassVar[str]
    #: The stages it has, a subset of :data:`STAGES` in that order.
    stages: ClassVar[tuple[str, ...]] = STAGES
    #: The default ``--results`` folder (several: the study reads them all and writes into the first).
    results: ClassVar[str | tuple[str, ...]] = "results"
    #: The default ``--seeds``; None: the study takes no ``--seeds``.
    seeds: ClassVar[tuple[int, ...] | None] = None
    #: Whether it runs jobs (and so takes the backend's options).
    jobs: ClassVar[bool] = True
    #: Whether the report is written after every evaluation phase (a long study stopped early keeps what it measured).
    report_each_phase: ClassVar[bool] = False

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        """Add the study's own options."""

    def epilog(self) -> str | None:
        """More ``--help`` text, after the options."""
        return None

    def summary(self) -> str:
        """The first sentence of the study's docstring (its line in ``python -m experiments --help``)."""
        paragraph = " ".join((self.__doc__ or "").strip().split("\n\n")[0].split())
        return paragraph.split(". ")[0].rstrip(".") + "."

    def check(self, parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
        """Refuse options that do not go together (``parser.error``), and fill in derived defaults."""

    def default_results(self, args: argparse.Namespace) -> str | list[str]:
        """The results folder (or folders) when ``--results`` is not given."""
        return self.results if isinstance(self.results, str) else list(self.results)

    def output_folder(self, args: argparse.Namespace) -> str:
        """Where the study writes its JSON, Markdown and figures (by default the results folder)."""
        return str(args.results)

    def training_specs(self, args: argparse.Namespace) -> list[TrainSpec]:
        """The runs the study trains."""
        return []

    def evaluations(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> Plan:
        """The evaluation phases, given the finished runs (see :data:`Plan`)."""
        yield from ()

    def measure(self, args: argparse.Namespace, runs: Mapping[str, dict[str, Any]]) -> dict[str, Any]:
        """Outputs measured in this process (small model runs, not jobs): JSON file name -> data."""
        return {}

    def report(self, args: argparse.Namespace, evidence: Evidence) -> dict[str, Any]:
        """The JSON outputs (file name -> data) of the evaluations; pure."""
        return {}

    def outputs(self, args: argparse.Namespace) -> tuple[str, ...]:
        """The JSON outputs that the ``table`` stage reads back (and :class:`Evidence` ``existing`` holds)."""
        return ()

    def tables(self, args: argparse.Namespace, outputs: Mapping[str, Any], results: str) -> dict[str, Any]:
        """The Markdown (file name -> text) from the saved JSON ``outputs``; may also rewrite a JSON output."""
        return {}

    def figures(self, args: argparse.Namespace, results: str) -> list[str]:
        """Draw the study's figures from the saved results; return the files written.

        :raises MissingResults: when the results folder holds none of the data they are drawn from.
        """
        return []


class MissingResults(FileNotFoundError):
    """A stage found nothing to work from in the results folder."""


def write_outputs(folder: str, outputs: Mapping[str, Any]) -> list[str]:
    """Write ``outputs`` into ``folder``: ``.json`` names as JSON, the others as text; return the paths."""
    paths = []
    for name, data in outputs.items():
        path = os.path.join(folder, name)
        if name.endswith(".json"):
            write_json(path, data)
        else:
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
            with open(path, "w") as f:
                f.write(data)
        paths.append(path)
    return paths


def read_outputs(study: Study, args: argparse.Namespace, required: bool) -> dict[str, Any]:
    """The study's saved JSON outputs; with ``required``, a clear error for a missing one."""
    folder = study.output_folder(args)
    found = {}
    for name in study.outputs(args):
        path = os.path.join(folder, name)
        if os.path.exists(path):
            found[name] = read_json(path)
        elif required:
            raise MissingResults(
                f"{folder} has no {name}: the table stage writes the Markdown from it; run the evaluate stage first "
                f"(python -m experiments {study.name} --stages evaluate)"
            )
    return found


def run(study: Study, args: argparse.Namespace, backend: Backend | None) -> list[str]:
    """Apply the stages of ``args.stages`` to ``study``; return the files written.

    :param study: the study.
    :param args: its parsed command line (``results``, ``stages`` and the study's own options).
    :param backend: runs the jobs (None for a study or stages without jobs).
    :raises MissingResults: when a stage has nothing to work from (no finished run to evaluate, no JSON
        to write the Markdown from, no data for the figures).
    """
    stages, results = list(args.stages), str(args.results)
    output = study.output_folder(args)
    written: list[str] = []
    if "train" in stages:
        specs = study.training_specs(args)
        if specs:
            assert backend is not None, "training needs a backend"
            backend.run(specs, results, "training")
    runs = {record["name"]: record for record in ResultsLayout(results).run_records()}
    if "evaluate" in stages:
        phases: list[tuple[Phase, list[dict[str, Any]]]] = []
        existing = read_outputs(study, args, required=False)
        plan = study.evaluations(args, runs)
        reply: list[dict[str, Any]] | None = None
        while True:
            try:
                phase = plan.send(reply) if reply is not None else next(plan)
            except StopIteration:
                break
            assert backend is not None, "evaluations need a backend"
            reply = backend.run(phase.specs, results, phase.label)
            phases.append((phase, reply))
            if study.report_each_phase:
                written += write_outputs(output, study.report(args, Evidence(runs, phases, existing)))
        written += write_outputs(output, study.measure(args, runs))
        written += write_outputs(output, study.report(args, Evidence(runs, phases, existing)))
    if "table" in stages:
        written += write_outputs(output, study.tables(args, read_outputs(study, args, required=True), results))
    if "figures" in stages:
        written += study.figures(args, results)
    return list(dict.fromkeys(written))
