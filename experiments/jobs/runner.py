"""Running jobs: :func:`execute` runs one spec; a backend runs many.

A backend takes specs and a results folder and returns the records in the specs' order:
``backend.run(specs, results, label) -> list[dict]``. Each job is ``execute(spec, results)``, a
module-level function of picklable data, so a backend may run it in another process or on another
machine. A failed job is reported with its spec and traceback after the others have finished, as
:class:`JobsFailed`.

- ``local`` (the default, nothing extra installed) is a pool of spawned processes, one job per
  process at a time, with one torch thread each.
- ``ray`` (``pip install "sb3-safedqn[ray]"``) runs every job as a Ray task with one CPU, on a local
  Ray or an existing cluster, and retries a failed job once. Its workers either write to the
  results folder themselves (``storage="shared"``: the folder is the same path on every node) or
  send what they wrote back to the driver through Ray's object store (``storage="driver"``). See
  :class:`RayBackend` and docs/scaling.md. Ray is imported only when this backend is built (it is an
  optional dependency, and heavy to import).
"""

from __future__ import annotations

import hashlib
import importlib.util
import multiprocessing as mp
import os
import shutil
import socket
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import torch as th
from tqdm import tqdm

from experiments.jobs.evaluation import cache_file, evaluate
from experiments.jobs.records import ResultsLayout
from experiments.jobs.specs import EvalSpec, Spec, TrainSpec, spec_to_dict
from experiments.jobs.training import train


def execute(spec: Spec, results: str) -> dict[str, Any]:
    """Run one job with one torch thread, and return its JSON record."""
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
    """Some jobs raised; ``failures`` holds ``(spec, traceback text)`` for each, of ``total`` jobs run."""

    def __init__(self, failures: list[tuple[Spec, str]], total: int | None = None) -> None:
        self.failures, self.total = failures, total
        details = "\n\n".join(f"job {spec_to_dict(spec)} failed:\n{text}" for spec, text in failures)
        super().__init__(f"{len(failures)} job(s) failed\n\n{details}")

    def summary(self) -> list[str]:
        """One line per reason (the traceback's last line, the job's own name aside), with how many jobs it
        stopped and the first of them's error."""
        by_reason: dict[str, list[tuple[Spec, str]]] = {}
        for spec, text in self.failures:
            lines = [line for line in text.strip().splitlines() if line.strip()]
            error = lines[-1] if lines else "unknown error"
            name = spec.name if isinstance(spec, TrainSpec) else spec.run
            by_reason.setdefault(error.replace(name, "<run>"), []).append((spec, error))
        of = "" if self.total is None else f" of {self.total}"
        return [
            f"{len(jobs)}{of} job(s) failed with {jobs[0][1]}"
            + ("" if len(jobs) == 1 else f" (the first of them, {_job_name(jobs[0][0])}; the others alike)")
            for jobs in by_reason.values()
        ]


class Backend(Protocol):
    """Runs jobs (see the module docstring); a context manager that stops its workers on exit, at once on an error."""

    #: CPU seconds the jobs took in their worker processes, summed over every run.
    job_cpu_seconds: float

    def run(self, specs: Sequence[Spec], results: str, label: str = "jobs") -> list[dict[str, Any]]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Backend: ...

    def __exit__(self, *exc_info: Any) -> None: ...


def _guarded(item: tuple[int, Spec, str]) -> tuple[int, dict[str, Any] | None, str | None, float]:
    """(index, record or None, traceback or None, the job's CPU seconds in this process)."""
    index, spec, results = item
    started = time.process_time()
    try:
        return index, execute(spec, results), None, time.process_time() - started
    except Exception:
        return index, None, traceback.format_exc(), time.process_time() - started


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
        #: CPU seconds the jobs took in their worker processes, summed over every run (failed ones included).
        self.job_cpu_seconds = 0.0
        self._pool: Any = None

    def run(self, specs: Sequence[Spec], results: str, label: str = "jobs") -> list[dict[str, Any]]:
        specs = list(specs)
        if not specs:
            return []
        items = [(index, spec, results) for index, spec in enumerate(specs)]
        records: list[dict[str, Any] | None] = [None] * len(specs)
        failures: list[tuple[Spec, str]] = []
        with tqdm(total=len(specs), desc=label, unit=" jobs", disable=not self.progress) as bar:
            for index, record, error, cpu_seconds in self._map(items):
                self.job_cpu_seconds += cpu_seconds
                if error is not None:
                    failures.append((specs[index], error))
                    bar.write(f"{label}: job {index} ({type(specs[index]).__name__}) failed; the others go on")
                records[index] = record
                bar.update(1)
        if failures:
            raise JobsFailed(failures, len(specs))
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


Job = Callable[[Spec, str], dict[str, Any]]
#: Where the Ray backend's workers write: the results folder itself, or their own folder, whose files go back to the driver.
STORAGES = ("shared", "driver")


class RayBackend:
    """Every job a Ray task with one CPU (``num_cpus=1``), on a local Ray or an existing cluster.

    Ray is started (or joined) when the backend is built and stopped on ``close`` if this backend
    started it; a Ray that was already initialised (``ray.init`` in the caller) is used as it is.
    Jobs are submitted at once and Ray runs as many as there are CPUs; the progress bar moves as
    they finish, in any order, and the records come back in the specs' order.

    A job that raises, or whose worker dies, is reported with its spec and traceback and submitted
    once more (``retries``); the other jobs keep running, and the jobs that still failed are raised
    together as :class:`JobsFailed` once all have finished, as the local backend does. A retried
    training job continues from its last checkpoint (with ``storage="driver"``, when it runs on the
    node that holds it: the retry asks Ray for that node first).

    Where results live (``storage``):

    - ``"shared"`` (the default): workers read and write the results folder directly, as the local
      backend's processes do. The folder must be the same absolute path on every node (shared
      storage, e.g. NFS; on one machine it always is). Resuming is exactly the local backend's.
    - ``"driver"``: for clusters without shared storage. The driver sends each job the files it
      reads (a run's record; an evaluation's checkpoint and cached result) through Ray's object
      store; the worker runs the job in a folder of its own and sends back every file the job wrote
      (run records, the selected and last checkpoints, evaluation caches), which the driver writes
      into the results folder. The driver's folder then holds everything the local backend's would.
      An unfinished training run's checkpoints and replay buffers stay on the worker's node (in
      ``worker_dir``): an interrupted run continues from them when it runs on that node again, and
      starts over on any other node.

    :param address: the cluster: None starts a local Ray (or joins ``RAY_ADDRESS``), ``"auto"`` joins
        the cluster this machine belongs to, ``"ray://host:port"`` connects through Ray Client.
    :param storage: ``"shared"`` or ``"driver"`` (see above).
    :param runtime_env: Ray's runtime environment for the tasks, e.g.
        :func:`working_dir_runtime_env` to send this checkout to a cluster whose nodes lack it.
    :param num_cpus: CPUs of a local Ray that this backend starts (None: all cores); not for a cluster.
    :param retries: how many times a failed job is submitted again.
    :param progress: show a progress bar of finished jobs.
    :param job: the function each task runs, ``job(spec, results) -> record``; a module-level function.
    :param worker_dir: with ``storage="driver"``, the workers' folder for unfinished training runs
        (default: ``sb3-safedqn-ray`` in the node's temporary folder).
    :param init_kwargs: more arguments for ``ray.init`` when this backend starts or joins Ray.
    """

    def __init__(
        self,
        address: str | None = None,
        storage: str = "shared",
        runtime_env: dict[str, Any] | None = None,
        num_cpus: int | None = None,
        retries: int = 1,
        progress: bool = True,
        job: Job = execute,
        worker_dir: str | None = None,
        **init_kwargs: Any,
    ) -> None:
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
        if not isinstance(retries, int) or isinstance(retries, bool) or retries < 0:
            raise ValueError(f"retries must be an int >= 0, got {retries!r}")
        if num_cpus is not None and (not isinstance(num_cpus, int) or isinstance(num_cpus, bool) or num_cpus < 1):
            raise ValueError(f"num_cpus must be None or an int >= 1, got {num_cpus!r}")
        if num_cpus is not None and address is not None:
            raise ValueError("num_cpus is for a local Ray that this backend starts; a cluster (address) has its own CPUs")
        if not callable(job):
            raise TypeError(f"job must be a function job(spec, results) -> record, got {job!r}")
        try:
            import ray  # optional (the ray extra), and slow to import: only for this backend
        except ImportError as error:
            raise ImportError('the ray backend needs Ray: pip install "sb3-safedqn[ray]"') from error
        self.storage, self.retries, self.progress, self.job, self.worker_dir = storage, retries, progress, job, worker_dir
        #: CPU seconds the jobs took in their worker processes, summed over every run and attempt.
        self.job_cpu_seconds = 0.0
        self._ray = ray
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            # A local Ray's workers import the code this driver runs, wherever it was imported from
            # (not only what the driver's folder or an installed copy holds).
            job_env = runtime_env if runtime_env is not None or address is not None else _local_code_env()
            if address is None:
                # Ray starts its workers at niceness 15, below every other process: on a shared machine
                # the jobs (this backend's whole work) would starve. They run at the driver's priority
                # unless RAY_worker_niceness says otherwise.
                os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(address=address, num_cpus=num_cpus, runtime_env=job_env, **init_kwargs)
        elif address is not None or num_cpus is not None or init_kwargs:
            raise ValueError("Ray is already initialised in this process: pass no address, num_cpus or ray.init arguments")
        # Retries are the driver's (``retries``), so that every failure is reported and counted alike.
        self._task = ray.remote(_ray_task)
        self._options: dict[str, Any] = {"num_cpus": 1, "max_retries": 0, "runtime_env": runtime_env}
        self._pending: dict[Any, tuple[int, int]] = {}

    def run(self, specs: Sequence[Spec], results: str, label: str = "jobs") -> list[dict[str, Any]]:
        specs = list(specs)
        if not specs:
            return []
        # The workers' working folder is not the driver's (a runtime_env working_dir is unpacked elsewhere).
        results = os.path.abspath(results)
        records: list[dict[str, Any] | None] = [None] * len(specs)
        failures: list[tuple[Spec, str]] = []
        shipped: dict[str, Any] = {}  # each input file is put into the object store once per run()
        with tqdm(total=len(specs), desc=label, unit=" jobs", disable=not self.progress) as bar:
            for index, spec in enumerate(specs):
                self._submit(index, 0, spec, results, shipped)
            while self._pending:
                [ref], _ = self._ray.wait(list(self._pending), num_returns=1)
                index, attempt = self._pending.pop(ref)
                spec = specs[index]
                outcome = self._outcome(ref)
                self.job_cpu_seconds += outcome["cpu_seconds"]
                if outcome["error"] is None:
                    _write_outputs(results, outcome["outputs"])
                    records[index] = outcome["record"]
                    bar.update(1)
                    continue
                where = f"job {index} ({type(spec).__name__} {_job_name(spec)})"
                if attempt < self.retries:
                    bar.write(f"{label}: {where} failed (attempt {attempt + 1}); retrying once more:\n{outcome['error']}")
                    self._submit(index, attempt + 1, spec, results, shipped, outcome["node"])
                else:
                    bar.write(f"{label}: {where} failed (attempt {attempt + 1}); the others go on")
                    failures.append((spec, outcome["error"]))
                    bar.update(1)
        if failures:
            raise JobsFailed(failures, len(specs))
        return records  # type: ignore[return-value]

    def _submit(
        self, index: int, attempt: int, spec: Spec, results: str, shipped: dict[str, Any], node: str | None = None
    ) -> None:
        files = {}
        if self.storage == "driver":
            for relative in _job_inputs(spec, results):
                if relative not in shipped:
                    with open(os.path.join(results, relative), "rb") as f:
                        shipped[relative] = self._ray.put(f.read())
                files[relative] = shipped[relative]
        options = dict(self._options)
        if node is not None and self.storage == "driver" and isinstance(spec, TrainSpec):
            from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy  # ray is optional

            # The run's checkpoints are on that node: prefer it, but run elsewhere if it is gone.
            options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(node, soft=True)
        ref = self._task.options(**options).remote(self.job, spec, results, self.storage, files, self.worker_dir)
        self._pending[ref] = (index, attempt)

    def _outcome(self, ref: Any) -> dict[str, Any]:
        try:
            return self._ray.get(ref)
        except self._ray.exceptions.RayError as error:  # the worker died, or the task could not run
            error_text = f"{type(error).__name__}: {error}"
            return {"record": None, "outputs": {}, "error": error_text, "node": None, "cpu_seconds": 0.0}

    def close(self) -> None:
        """Stop Ray if this backend started it."""
        if self._owns_ray and self._ray.is_initialized():
            self._ray.shutdown()
        self._pending.clear()

    def __enter__(self) -> RayBackend:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        if exc_info[0] is not None:  # interrupted: do not wait for the running jobs
            for ref in list(self._pending):
                self._ray.cancel(ref, force=True)
        self.close()


def working_dir_runtime_env(root: str = ".", excludes: Sequence[str] = ()) -> dict[str, Any]:
    """A Ray runtime environment that sends this checkout to every worker: the repository as the
    working folder (so ``experiments`` and ``sb3_safedqn`` import) and ``envs/freeflight`` as a module.
    The results, the virtual environment and git's files stay behind; the dependencies (torch,
    Stable-Baselines3, ...) must be installed on the nodes.

    :param root: the repository's root.
    :param excludes: more paths to leave behind, in .gitignore syntax.
    """
    root = os.path.abspath(root)
    freeflight = os.path.join(root, "envs", "freeflight")
    if not os.path.isfile(os.path.join(freeflight, "__init__.py")) or not os.path.isdir(os.path.join(root, "experiments")):
        raise ValueError(f"{root} is not the repository's root (it needs experiments/ and envs/freeflight/)")
    left_behind = ["/results/", "/.venv/", "/.git/", "/demo_output/", "*.pkl", *excludes]
    return {"working_dir": root, "py_modules": [freeflight], "excludes": left_behind}


def _local_code_env() -> dict[str, Any]:
    """A runtime environment whose PYTHONPATH starts with the folders this process imports
    ``experiments``, ``sb3_safedqn`` and ``freeflight`` from."""
    folders: list[str] = []
    for package in ("experiments", "sb3_safedqn", "freeflight"):
        found = importlib.util.find_spec(package)
        if found is not None and found.submodule_search_locations:
            folder = os.path.dirname(os.path.abspath(list(found.submodule_search_locations)[0]))
            if folder not in folders:
                folders.append(folder)
    existing = [entry for entry in os.environ.get("PYTHONPATH", "").split(os.pathsep) if entry and entry not in folders]
    return {"env_vars": {"PYTHONPATH": os.pathsep.join(folders + existing)}}


def _job_name(spec: Spec) -> str:
    return spec.name if isinstance(spec, TrainSpec) else f"{spec.run}.{spec.checkpoint}"


def _job_inputs(spec: Spec, results: str) -> list[str]:
    """The files of the results folder that a job reads, relative to it (those that exist)."""
    layout = ResultsLayout(results)
    if isinstance(spec, TrainSpec):
        paths = [layout.run_record(spec.name)]
        if spec.warm_start is not None:
            paths.append(layout.checkpoint(spec.warm_start["run"], spec.warm_start.get("checkpoint", "selected")))
    else:
        paths = [layout.checkpoint(spec.run, spec.checkpoint), cache_file(spec, results)]
    return [os.path.relpath(path, results) for path in paths if os.path.exists(path)]


def _ray_task(
    job: Job, spec: Spec, results: str, storage: str, files: dict[str, Any], worker_dir: str | None
) -> dict[str, Any]:
    """One Ray task: the job's record (or the traceback) and, with driver storage, the files it wrote."""
    import ray  # optional: this runs on a Ray worker only

    started = time.process_time()
    outcome: dict[str, Any] = {"record": None, "outputs": {}, "error": None, "node": ray.get_runtime_context().get_node_id()}
    try:
        if storage == "shared":
            outcome["record"] = job(spec, results)
        else:
            outcome["record"], outcome["outputs"] = _run_in_own_folder(job, spec, results, files, worker_dir)
    except Exception:
        outcome["error"] = traceback.format_exc()
    return {**outcome, "cpu_seconds": time.process_time() - started}


def _run_in_own_folder(
    job: Job, spec: Spec, results: str, files: dict[str, Any], worker_dir: str | None
) -> tuple[dict[str, Any], dict[str, bytes]]:
    """Run ``job`` in a results folder of the worker's, holding the files the driver sent; return its
    record and the files it wrote there (relative path to bytes). A training job's folder is kept
    per run on this node (its unfinished checkpoints, for resuming); any other job's is temporary."""
    import ray  # optional: this runs on a Ray worker only

    base = worker_dir or os.path.join(tempfile.gettempdir(), "sb3-safedqn-ray")
    # One folder per driver's results folder, so that two studies never share a run's checkpoints.
    study = hashlib.sha256(f"{socket.gethostname()}:{results}".encode()).hexdigest()[:16]
    if isinstance(spec, TrainSpec):
        root = os.path.join(base, study, "training", spec.name)
        keep = os.path.relpath(ResultsLayout(root).work_dir(spec.name), root)
        _clear(root, keep)  # only what the driver sends now counts, and the run's own checkpoints
    else:
        os.makedirs(base, exist_ok=True)
        root, keep = tempfile.mkdtemp(dir=base, prefix="job-"), None
    try:
        for relative, ref in files.items():
            _write_file(os.path.join(root, relative), ray.get(ref))
        record = job(spec, root)
        outputs = {}
        for folder, _, names in os.walk(root):
            for name in names:
                relative = os.path.relpath(os.path.join(folder, name), root)
                if relative not in files and (keep is None or not _inside(relative, keep)):
                    with open(os.path.join(root, relative), "rb") as f:
                        outputs[relative] = f.read()
    except BaseException:
        if keep is None:
            shutil.rmtree(root, ignore_errors=True)
        raise
    shutil.rmtree(root, ignore_errors=True)  # finished: everything it wrote goes to the driver
    return record, outputs


def _inside(relative: str, folder: str) -> bool:
    return relative == folder or relative.startswith(folder + os.sep)


def _clear(root: str, keep: str) -> None:
    """Remove everything in ``root`` except ``keep`` (a relative folder), creating ``root`` if needed."""
    os.makedirs(root, exist_ok=True)
    for folder, dirs, names in os.walk(root, topdown=True):
        relative_folder = os.path.relpath(folder, root)
        dirs[:] = [d for d in dirs if not _inside(os.path.normpath(os.path.join(relative_folder, d)), keep)]
        for name in names:
            os.remove(os.path.join(folder, name))


def _write_file(path: str, data: bytes) -> None:
    """Write atomically: a reader never sees half a file."""
    folder = os.path.dirname(path)
    os.makedirs(folder, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=folder, prefix=".tmp-")
    try:
        with os.fdopen(handle, "wb") as f:
            f.write(data)
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.remove(temporary)
        raise


def _write_outputs(results: str, outputs: dict[str, bytes]) -> None:
    for relative, data in outputs.items():
        normal = os.path.normpath(relative)
        if os.path.isabs(normal) or normal == ".." or normal.startswith(".." + os.sep):
            raise ValueError(f"a worker sent a file outside the results folder: {relative!r}")
        _write_file(os.path.join(results, normal), data)


#: Backends by the name ``--backend`` takes.
BACKENDS: dict[str, Callable[..., Backend]] = {"local": LocalBackend, "ray": RayBackend}


def make_backend(name: str, **options: Any) -> Backend:
    """The backend called ``name``, built with ``options`` (``processes`` for ``local``; :class:`RayBackend`'s for ``ray``)."""
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {sorted(BACKENDS)}, got {name!r}")
    return BACKENDS[name](**options)
