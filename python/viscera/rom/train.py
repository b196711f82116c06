"""Training: solve the pending load cases of a snapshot store, in parallel with Dask.

Each case is one Dask task. The task receives the store's *path* and the case index, opens the
store itself, solves the case with the full nonlinear elastic model and writes the result into the
store (:meth:`~viscera.rom.store.SnapshotStore.write_case`); only a few statistics travel back to
the client, so nothing is lost if the client dies and no data pass through the scheduler. The
workers therefore need the store's directory on a shared file system.

Threads. The engine parallelises assembly with rayon, which sizes its pool from
``RAYON_NUM_THREADS`` when the engine is first used in a process. Cases are independent, so one
engine thread per task and one task per core is the fastest use of a machine: the local cluster
starts one single-threaded worker process per core with ``RAYON_NUM_THREADS=1`` in its
environment, and on an existing cluster a worker plugin sets ``RAYON_NUM_THREADS=1`` in every
worker that has not set it (effective if the engine has not yet run in that worker; start workers
as ``RAYON_NUM_THREADS=1 dask worker ...`` to be sure).
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import viscera as vc
from viscera.rom.design import LoadCase
from viscera.rom.problem import OrganProblem
from viscera.rom.store import SnapshotStore, StoreError

__all__ = ["Failure", "TrainSummary", "map_tasks", "solve_case", "train", "SERIAL", "WORKER_ENV"]

#: ``scheduler=SERIAL`` runs the tasks one after another in the calling process, without Dask
SERIAL = "serial"

#: environment of the local cluster's worker processes (see the module docstring)
WORKER_ENV = {"RAYON_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

#: engine errors that mean "this load case cannot be solved", recorded in the store, not retried
CASE_FAILURES = (vc.NotConvergedError, vc.InvertedError, vc.SingularError)


@dataclass(frozen=True)
class Failure:
    """Returned (not raised) by a task function to report an expected failure quietly, with
    ``reason``; :func:`map_tasks` counts it as failed. (An exception raised by the task counts as
    failed too, with its type and message, but Dask also logs its traceback on the worker.)"""

    reason: str


@dataclass(frozen=True)
class TrainSummary:
    """What a :func:`train` call did.

    Attributes:
        done: cases completed in this call.
        failed: cases that failed in this call ({index: reason}), solver failures and crashes.
        skipped: cases already complete or failed before the call.
        seconds: wall time of the call [s].
        scheduler: ``"serial"``, ``"local"`` or the scheduler's address.
        n_workers: number of workers that ran the cases (0 if nothing was pending).
    """

    done: int
    failed: dict[int, str]
    skipped: int
    seconds: float
    scheduler: str
    n_workers: int
    case_stats: dict[int, dict[str, Any]] = field(default_factory=dict, repr=False)


# ----------------------------------------------------------------------------------------------
# generic parallel map


def _rayon_threads_plugin_class() -> type:
    """The worker plugin class that sets ``RAYON_NUM_THREADS=1`` (and the BLAS equivalents)
    unless a worker has set them. Built on first use so that importing this module does not
    import distributed; published as the module attribute ``_RayonThreads`` so that the workers
    unpickle it by reference (see ``__getattr__``)."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class _RayonThreads(WorkerPlugin):
        idempotent = True
        name = "viscera-threads"

        def setup(self, worker: Any) -> None:
            for k, v in WORKER_ENV.items():
                os.environ.setdefault(k, v)

    _RayonThreads.__module__ = __name__
    _RayonThreads.__qualname__ = "_RayonThreads"
    return _RayonThreads


def __getattr__(name: str) -> Any:
    if name == "_RayonThreads":
        cls = _rayon_threads_plugin_class()
        globals()[name] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: Environment variable that turns the local cluster's dashboard on at the "host:port" it names.
DASHBOARD_ENV = "VISCERA_DASK_DASHBOARD"


@contextlib.contextmanager
def _client(scheduler: str | None, n_workers: int | None) -> Iterator[tuple[Any, str, int]]:
    """(client, label, number of workers): a new local cluster, or a connection to ``scheduler``.
    The local cluster is closed on exit; an existing cluster is left running."""
    from distributed import Client, LocalCluster

    if scheduler is None:
        from dask.system import CPU_COUNT

        n = int(n_workers or CPU_COUNT)
        if n < 1:
            raise vc.ParameterError(f"n_workers = {n_workers} must be at least 1")
        # One single-threaded process per worker: a process per worker keeps rayon, BLAS and the
        # allocator of each case apart. Everything listens on loopback only. The scheduler's HTTP
        # server (health and metrics, and the dashboard where bokeh is installed) goes on a free
        # loopback port, so two trainings never clash on 8787; VISCERA_DASK_DASHBOARD gives its
        # "host:port" instead (on another interface only if the user names one).
        dashboard = os.environ.get(DASHBOARD_ENV) or "127.0.0.1:0"
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, env=dict(WORKER_ENV),
                          host="127.0.0.1", dashboard_address=dashboard, silence_logs=logging.ERROR) as cluster, \
                Client(cluster) as client:
            yield client, "local", n
        return
    try:
        client = Client(scheduler, timeout="20s")
    except OSError as e:
        raise ConnectionError(
            f"cannot reach the Dask scheduler at {scheduler} ({e}); start one (`dask scheduler`, then "
            "`RAYON_NUM_THREADS=1 dask worker ADDRESS`) or leave out --scheduler to use a local cluster"
        ) from None
    with client:
        client.register_plugin(getattr(sys.modules[__name__], "_RayonThreads")())
        n = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        yield client, scheduler, n


def map_tasks(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    *,
    scheduler: str | None = None,
    n_workers: int | None = None,
    desc: str,
    on_result: Callable[[Any, Any], None] | None = None,
    progress: bool = True,
    unit: str = "task",
    on_start: Callable[[str, int], None] | None = None,
    expected_s: float | None = None,
) -> tuple[list[Any], dict[int, str]]:
    """``fn`` over ``items`` as Dask tasks, with a progress bar (done, failed, time left).

    Args:
        fn: a module-level (picklable) function of one item. It should write its own results
            where they belong (a store) and return something small. Returning a :class:`Failure`
            or raising marks the item failed; failures are recorded, never fatal.
        items: picklable, small arguments (e.g. a path and an index, not arrays).
        scheduler: ``None`` starts a local cluster of ``n_workers`` processes (default: all
            cores) for this call; an address (``"tcp://host:8786"``) uses that running cluster;
            :data:`SERIAL` runs in this process without Dask (for debugging).
        desc: label of the progress bar.
        on_result: ``on_result(item, result)`` in this process after each success.
        progress: show the progress bar.
        unit: unit shown on the bar.
        on_start: ``on_start(label, n_workers)`` once the workers are ready (label: ``"serial"``,
            ``"local"`` or the scheduler address).
        expected_s: an estimate of the whole call [s], shown as the time left until the first
            item finishes (:func:`viscera.progress.progress`).

    Returns:
        (results aligned with ``items``, ``None`` where failed; {position in items: reason}).
    """
    from viscera.progress import progress as progress_bar

    items = list(items)
    results: list[Any] = [None] * len(items)
    failures: dict[int, str] = {}
    if not items:
        return results, failures

    with progress_bar(len(items), desc, unit, enabled=progress, expected_s=expected_s) as bar:
        counts = {"done": 0, "failed": 0}

        def record(i: int, res: Any, error: str | None) -> None:
            if error is None and isinstance(res, Failure):
                error = res.reason
            if error is None:
                results[i] = res
                counts["done"] += 1
                if on_result is not None:
                    on_result(items[i], res)
            else:
                failures[i] = error
                counts["failed"] += 1
                bar.write(f"{desc}: {unit} {_label(items[i])} failed: {error}")
            bar.update(1, **counts)

        if scheduler == SERIAL:
            if on_start is not None:
                on_start(SERIAL, 1)
            for i, item in enumerate(items):
                try:
                    res, err = fn(item), None
                except Exception as e:  # noqa: BLE001 - recorded, not fatal (the contract)
                    res, err = None, _reason(e)
                record(i, res, err)
            return results, failures

        from distributed import as_completed

        with _client(scheduler, n_workers) as (client, label, n):
            if on_start is not None:
                on_start(label, n)
            futures = client.map(fn, items, pure=False)
            position = {f.key: i for i, f in enumerate(futures)}
            try:
                for fut in as_completed(futures):
                    i = position[fut.key]
                    if fut.status == "error":
                        record(i, None, _reason(fut.exception()))
                    else:
                        record(i, fut.result(), None)
                    fut.release()
            except BaseException:
                client.cancel(futures)  # Ctrl-C: stop the remaining tasks; finished ones are stored
                raise
    return results, failures


def _reason(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _label(item: Any) -> str:
    return str(item[-1]) if isinstance(item, tuple) and item else str(item)


# ----------------------------------------------------------------------------------------------
# one case


def solve_case(problem: OrganProblem, case: LoadCase, *, n_increments: int = 5, tangents: str = "final",
               solver: vc.Solver | None = None) -> dict[str, Any]:
    """Solves one load case with the full nonlinear elastic model, in load increments.

    The force is ramped over the quasi-static time t in [0, 1] (t is the load factor) with step
    ``1 / n_increments``; when Newton fails the engine halves the step (cut-backs), so more
    increments than designed may converge. Every converged increment is kept, with its actual
    load factor. Raises ``viscera.NotConvergedError`` / ``InvertedError`` / ``SingularError``
    if the case cannot be solved.

    Returns a dict: ``load_factors`` (k,), ``displacements`` (k, 3n) [m], ``tangents``
    ({increment: CSC arrays of Model.assemble} or None) and ``stats``.
    """
    if tangents not in ("final", "none", "all"):
        raise vc.ParameterError(f"tangents = {tangents!r}; use final, none or all")
    t0 = time.perf_counter()
    model = problem.model(case.loads())  # one load per node of a probe patch
    state = model.new_state()
    solver = solver or vc.Solver()
    n = problem.mesh.n_nodes
    history = solver.quasi_static(model, state, 1.0, 1.0 / n_increments, record_nodes=np.arange(n))
    times = np.asarray(history["time"], dtype=np.float64)
    # The t = 0 records are the engine's initial ramp of the loads present at t = 0: none here,
    # so they are zero displacements and no snapshot.
    keep = times > 0.0
    load_factors = times[keep]
    if load_factors.size == 0 or abs(load_factors[-1] - 1.0) > 1e-9:
        raise vc.NotConvergedError(f"case {case.index}: the solve stopped at load factor "
                                   f"{load_factors[-1] if load_factors.size else 0.0:.4g} instead of 1")
    u = np.asarray(history["displacement"], dtype=np.float64)[keep].reshape(load_factors.size, 3 * n)
    chosen = {"final": [load_factors.size - 1], "none": [], "all": list(range(load_factors.size))}[tangents]
    tangent_arrays = {}
    for k in chosen:
        a = model.assemble(u[k].reshape(n, 3), tangent=True)
        tangent_arrays[k] = {"data": a["data"], "indices": a["indices"], "indptr": a["indptr"]}
    u_node = u[-1, 3 * case.node: 3 * case.node + 3]
    stats = {
        "increments": int(load_factors.size),
        "cutback_increments": int(load_factors.size - n_increments),
        "iterations": int(np.asarray(history["iterations"])[keep].sum()),
        "seconds": time.perf_counter() - t0,
        "loaded_node_displacement_m": float(np.linalg.norm(u_node)),
        "max_displacement_m": float(np.linalg.norm(u[-1].reshape(n, 3), axis=1).max()),
    }
    return {"load_factors": load_factors, "displacements": u, "tangents": tangent_arrays or None, "stats": stats}


# A worker process keeps its open stores (mesh, design) between tasks: keyed by path and uuid, so a
# store recreated at the same path is reopened.
_OPEN: dict[tuple[str, str], SnapshotStore] = {}


def _worker_store(path: str, store_uuid: str) -> SnapshotStore:
    store = _OPEN.get((path, store_uuid))
    if store is None:
        store = SnapshotStore.open(path, clean=False)  # never clean: other workers are writing
        if store.uuid != store_uuid:
            raise StoreError(f"the snapshot store at {path} was replaced during training; rerun training")
        _OPEN.clear()
        _OPEN[(path, store_uuid)] = store
    return store


def _train_task(item: tuple[str, str, int]) -> dict[str, Any] | Failure:
    """Dask task: solve case ``item[2]`` of the store at ``item[0]`` and write it there."""
    path, store_uuid, index = item
    store = _worker_store(path, store_uuid)
    if store.meta.get("design_kind") == "probe":  # a whole-surface probe design (viscera.rom.probe_design)
        from viscera.rom.probe_design import write_probe_case

        try:
            return write_probe_case(store, index)
        except CASE_FAILURES as e:
            reason = _reason(e)
            store.mark_failed(index, reason)
            return Failure(reason)
    try:
        out = solve_case(store.problem, store.cases[index], n_increments=store.n_increments, tangents=store.tangents)
    except CASE_FAILURES as e:
        reason = _reason(e)
        store.mark_failed(index, reason)
        return Failure(reason)
    stats = {**out["stats"], "pid": os.getpid(), "host": socket.gethostname()}  # who computed it
    store.write_case(index, out["load_factors"], out["displacements"], out["tangents"], stats)
    return stats


# ----------------------------------------------------------------------------------------------
# training


def train(store: SnapshotStore, *, scheduler: str | None = None, n_workers: int | None = None,
          progress: bool = True, retry_failed: bool = False) -> TrainSummary:
    """Solves the store's pending cases (and, with ``retry_failed``, its failed ones).

    Workers write into the store themselves; the call holds the store's lock (a second run on the
    same store raises ``StoreBusyError``) and first removes what a killed run left half-written, so
    a run killed at any moment resumes where it stopped when called again.

    Args:
        scheduler: see :func:`map_tasks` (``None``: local cluster; an address; ``"serial"``).
        n_workers: local cluster size (default: all cores, at most one per pending case).
        progress: show the progress bar (cases done, failed, time left).
    """
    t0 = time.monotonic()
    with store.lock():
        store._clean()
        store.reset_damaged()  # a case that fails its checksums is solved again
        todo = store.pending()
        if retry_failed:
            todo = sorted(set(todo) | set(store.failed()))
        skipped = len(store.cases) - len(todo)
        if not todo:
            return TrainSummary(0, {}, skipped, time.monotonic() - t0, scheduler or "local", 0)
        if scheduler is None:
            from dask.system import CPU_COUNT

            n_workers = min(int(n_workers or CPU_COUNT), len(todo))
        items = [(str(store.path.resolve()), store.uuid, i) for i in todo]
        stats: dict[int, dict[str, Any]] = {}
        used: dict[str, Any] = {"label": scheduler or "local", "n": 0}

        def started(label: str, n: int) -> None:
            used.update(label=label, n=n)

        _, failures = map_tasks(_train_task, items, scheduler=scheduler, n_workers=n_workers, desc="train",
                                unit="case", progress=progress, on_start=started,
                                on_result=lambda item, res: stats.__setitem__(item[2], res))
    failed = {todo[i]: reason for i, reason in failures.items()}
    return TrainSummary(len(todo) - len(failed), failed, skipped, time.monotonic() - t0, used["label"], used["n"],
                        stats)
