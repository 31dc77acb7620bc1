"""The results folder: where each job reads and writes, JSON input and output, and the run records' algorithm.

Layout (``--results DIR``, ``results`` by default)::

    runs/<run>.json                   a finished training run (its curve, settings and spec)
    checkpoints/<run>.selected.zip    the checkpoint with the best validation score
    checkpoints/<run>.last.zip        the model at the end of training
    checkpoints/<run>.t<n>.zip        the model at n transitions (a milestone of the run's spec)
    checkpoints/<run>/                an unfinished run: SB3 checkpoints, replay buffer, state.json
    cache/evaluations/*.json          finished evaluation jobs (skipped when run again)
    table1.json, table1.md, routes.json, attacks.json, figures/*.png, analysis.md
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass
from typing import Any


def read_json(path: str) -> Any:
    with open(path) as f:
        return json.load(f)


def write_json(path: str, data: Any) -> None:
    """Write atomically: a reader (or a resumed run) never sees half a file."""
    folder = os.path.dirname(path) or "."
    os.makedirs(folder, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".json")
    try:
        with os.fdopen(handle, "w") as f:
            json.dump(data, f, indent=1)
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.remove(temporary)
        raise


@dataclass(frozen=True)
class ResultsLayout:
    """The paths of one results folder.

    :param root: the folder.
    """

    root: str

    def run_record(self, run: str) -> str:
        return os.path.join(self.root, "runs", f"{run}.json")

    def checkpoint(self, run: str, which: str) -> str:
        """``which`` is ``"selected"`` (best validation score), ``"last"`` (end of training) or a milestone
        ``"t<transitions>"`` (:func:`milestone_checkpoint`)."""
        if not is_checkpoint(which):
            raise ValueError(f"checkpoint must be one of {CHECKPOINTS} or a milestone 't<transitions>', got {which!r}")
        return os.path.join(self.root, "checkpoints", f"{run}.{which}.zip")

    def work_dir(self, run: str) -> str:
        return os.path.join(self.root, "checkpoints", run)

    def evaluation_cache(self, key: str) -> str:
        return os.path.join(self.root, "cache", "evaluations", f"{key}.json")

    def output(self, name: str) -> str:
        return os.path.join(self.root, name)

    @property
    def figures(self) -> str:
        return os.path.join(self.root, "figures")

    def run_records(self) -> list[dict[str, Any]]:
        """Every finished run's record, by name."""
        folder = os.path.join(self.root, "runs")
        if not os.path.isdir(folder):
            return []
        return [read_json(os.path.join(folder, name)) for name in sorted(os.listdir(folder)) if name.endswith(".json")]


CHECKPOINTS = ("selected", "last")


def milestone_checkpoint(timesteps: int) -> str:
    """The checkpoint name of a run's model at ``timesteps`` transitions (a ``TrainSpec.milestones`` entry)."""
    return f"t{timesteps}"


def is_checkpoint(which: Any) -> bool:
    """Whether ``which`` names a checkpoint: one of :data:`CHECKPOINTS` or a milestone."""
    return isinstance(which, str) and (which in CHECKPOINTS or re.fullmatch(r"t[1-9]\d*", which) is not None)


def record_algorithm(record: dict[str, Any]) -> str:
    """The algorithm of a run record. The first records (the default budget's first runs in
    ``results/runs`` and the paper budget's first in ``results/paper/runs``, 24 in all) have no
    ``algorithm`` field; their model name says it ("SafeDQN-X", "DQN-10")."""
    if "algorithm" in record:
        return record["algorithm"]
    model = record.get("model", "")
    if model.startswith("SafeDQN"):
        return "SafeDQN"
    if model.startswith("DQN"):
        return "DQN"
    raise ValueError(f"run record {record.get('name')!r} names no algorithm and its model {model!r} does not say one")
