"""Running jobs: :func:`execute` runs one spec; a backend runs many.

A backend takes specs and a results folder and returns the records in the specs' order:
``backend.run(specs, results, label) -> list[dict]``. Each job is ``execute(spec, results)``, a
module-level function of picklable data, so a backend may run it in another process or on another
machine, provided that machine sees the same results folder (shared storage). A failed job is
reported with its spec and traceback after the others have finished, as :class:`JobsFailed`.

``local`` (the default, nothing extra installed) is a pool of spawned processes, one job per
process at a time, with one torch thread each.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from experiments.specs import EvalSpec, Spec, TrainSpec, spec_to_dict


def execute(spec: Spec, results: str) -> dict[str, Any]:
    """Run one job with one torch thread, and return its JSON record."""
    import torch as th

    from experiments.evaluation import evaluate
    from experiments.training import train

    threads = th.get_num_threads()
    th.set_num_threads(1)
    try:
        if isinstance(spec, TrainSpec):
            return train(spec, results)
        if isinstance(spec, EvalSpec):
            return evaluate(spec, results)
        raise TypeError(f"execute takes a TrainSpec or an EvalSpec, got {type(spec).__name__}")
    finally:
        th.set_num_threads(threads)


class JobsFailed(RuntimeError):
    """Some jobs raised; ``failures`` holds ``(spec, traceback text)`` for each."""

    def __init__(self, failures: list[tuple[Spec, str]]) -> None:
        self.failures = failures
        details = "\n\n".join(f"job {spec_to_dict(spec)} failed:\n{text}" for spec, text in failures)
        super().__init__(f"{len(failures)} job(s) failed\n\n{details}")


class Backend(Protocol):
    """Runs jobs (see the module docstring); a context manager that stops its workers on exit, at once on an error."""

    def run(self, specs: Sequence[Spec], results: str, label: str = "jobs") -> list[dict[str, Any]]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Backend: ...

    def __exit__(self, *exc_info: Any) -> None: ...


def _guarded(item: tuple[int, Spec, str]) -> tuple[int, dict[str, Any] | None, str | None]:
    index, spec, results = item
    try:
        return index, execute(spec, results), None
    except Exception:
        return index, None, traceback.format_exc()


class LocalBackend:
    """A pool of spawned worker processes on this machine, kept for the backend's life (close it, or use
    ``with``), so that the stages of a pipeline do not pay for starting workers again.

    :param processes: workers; by default one per CPU core. With 1 the jobs run in this process.
    :param progress: show a progress bar of finished jobs.
    """

    def __init__(self, processes: int | None = None, progress: bool = True) -> None:
        processes = (os.cpu_count() or 1) if processes is None else processes
        if not isinstance(processes, int) or isinstance(processes, bool) or processes < 1:
            raise ValueError(f"processes must be an int >= 1, got {processes!r}")
        self.processes, self.progress = processes, progress
        self._pool: Any = None

    def run(self, specs: Sequence[Spec], results: str, label: str = "jobs") -> list[dict[str, Any]]:
        from tqdm import tqdm

        specs = list(specs)
        if not specs:
            return []
        items = [(index, spec, results) for index, spec in enumerate(specs)]
        records: list[dict[str, Any] | None] = [None] * len(specs)
        failures: list[tuple[Spec, str]] = []
        with tqdm(total=len(specs), desc=label, unit=" jobs", disable=not self.progress) as bar:
            for index, record, error in self._map(items):
                if error is not None:
                    failures.append((specs[index], error))
                    bar.write(f"{label}: job {index} ({type(specs[index]).__name__}) failed; the others go on")
                records[index] = record
                bar.update(1)
        if failures:
            raise JobsFailed(failures)
        return records  # type: ignore[return-value]

    def _map(self, items: list) -> Any:
        if self.processes == 1 or len(items) == 1:
            return map(_guarded, items)
        if self._pool is None:
            self._pool = mp.get_context("spawn").Pool(self.processes)
        return self._pool.imap_unordered(_guarded, items)

    def close(self) -> None:
        """Stop the worker processes."""
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> LocalBackend:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        if self._pool is not None and exc_info[0] is not None:
            self._pool.terminate()  # interrupted: do not wait for the running jobs
        self.close()


#: Backends by the name ``--backend`` takes. Ray (issue 13) registers here.
BACKENDS: dict[str, Callable[..., Backend]] = {"local": LocalBackend}


def make_backend(name: str, **options: Any) -> Backend:
    """The backend called ``name``, built with ``options`` (``processes`` for ``local``)."""
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {sorted(BACKENDS)}, got {name!r}")
    return BACKENDS[name](**options)
