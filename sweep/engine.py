"""Running a sweep on Dask: an embedded local cluster, or an existing one by its address.

* **Cluster.** By default a :class:`distributed.LocalCluster` on 127.0.0.1: processes, one
  single-threaded worker per core (``workers``); ``scheduler="tcp://host:8786"`` connects a
  :class:`distributed.Client` to a running ``dask scheduler`` with its ``dask worker``\\ s
  instead. Nothing else changes.
* **Warm-up.** A :class:`distributed.WorkerPlugin` (:class:`WarmKernels`) runs every base
  scenario with every controller for three samples when a worker starts (or joins later), so
  the compiled kernels load once per worker, not once per row.
* **Tasks.** Rows go out in batches (``client.submit`` of :func:`sweep.task.run_batch`), at
  most two tasks per worker in flight; without ``batch_size`` a batch is about 1/8 of the rows
  left per worker (at most 16 rows), so batches shrink towards the end and no worker idles
  long. ``retries`` re-runs a task that raised; a task whose worker died is re-run by the
  scheduler on another (up to ``distributed.scheduler.allowed-failures`` times, 3), after
  which its rows are recorded as ``lost`` (and ``--resume`` runs them again).
* **Results** go to the :class:`~sweep.store.ResultStore` as they arrive; the rows do not
  depend on the number of workers or the order in which they finish (the seeds are per run).
* Every wait is bounded: no result for ``stall_timeout_s`` is an error, as is a scheduler that
  does not answer or has no worker within ``connect_timeout_s``.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import CancelledError
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from distributed import Client, LocalCluster, WorkerPlugin, wait
from distributed.client import Future
from distributed.comm.core import CommClosedError

from rti_nmpc.errors import RtiNmpcError

from .spec import Sweep, column_value
from .store import ResultStore
from .task import METRIC_COLUMNS, TIMING_COLUMNS, TaskRow, run_batch, warm_up, worker_info

MAX_BATCH = 16


class SweepError(RtiNmpcError, ValueError):
    """The sweep cannot go on (cluster unreachable, no worker, stalled); the message says
    what to do."""


class SweepInterrupted(Exception):
    """Ctrl-C (or a callback's KeyboardInterrupt): the rows done so far are written."""

    def __init__(self, stats: ExecStats) -> None:
        self.stats = stats
        super().__init__("interrupted")


@dataclass
class ExecOptions:
    """How to run a sweep (none of this changes the rows)."""

    workers: int | None = None
    scheduler: str | None = None
    batch_size: int | None = None
    retries: int = 2
    progress: bool = True
    stall_timeout_s: float = 600.0
    connect_timeout_s: float = 30.0


@dataclass
class ExecStats:
    """What an execution did. ``wall_s`` runs from the first task sent to the last result
    (cluster start-up and warm-up excluded: ``startup_s``, ``warm_s``)."""

    rows_total: int = 0
    rows_skipped: int = 0
    rows_run: int = 0
    rows_error: int = 0
    rows_lost: int = 0
    tasks: int = 0
    workers: int = 0
    startup_s: float = 0.0
    warm_s: float = 0.0
    wall_s: float = 0.0
    run_time_s: float = 0.0

    def overhead_per_row_s(self) -> float | None:
        """Wall time per row times workers, minus the rows' own mean time, s."""
        if not self.rows_run or not self.workers:
            return None
        return self.wall_s * self.workers / self.rows_run - self.run_time_s / self.rows_run


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def result_columns(sweep: Sweep) -> list[tuple[str, str]]:
    """The table's columns (name, kind) for ``sweep``."""
    cols = [
        ("run", "int"),
        ("scenario", "str"),
        ("controller", "str"),
        ("replicate", "int"),
        ("seed", "int"),
    ]
    cols += list(sweep.param_types().items())
    cols += [("status", "str"), ("error", "str"), ("success", "bool")]
    return cols + list(METRIC_COLUMNS) + list(TIMING_COLUMNS)


class WarmKernels(WorkerPlugin):
    """Runs each base scenario with each controller for three samples on every worker, once,
    when the plugin is registered or the worker joins (loads the compiled kernels)."""

    def __init__(self, sweep: Sweep) -> None:
        self.bases = sweep.scenarios
        p = sweep.point(0)
        self.samples: list[tuple[int, list[tuple[str, Any]]]] = []
        for si in range(len(sweep.scenarios)):
            for ctrl in sweep.controllers:
                self.samples.append((si, sweep.keys_for(p, ctrl)))
        self.warm_s = 0.0

    def setup(self, worker: Any) -> None:
        self.warm_s = warm_up(self.bases, self.samples)


def _ignore_sigint() -> Any:
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGINT, signal.SIG_IGN)


def _restore_sigint(old: Any) -> None:
    if old is not None:
        signal.signal(signal.SIGINT, old)


@contextmanager
def dask_client(opts: ExecOptions) -> Iterator[tuple[Client, int]]:
    """A client on the embedded cluster (``opts.workers`` processes) or on ``opts.scheduler``,
    with the number of workers; both are closed on exit."""
    cluster: LocalCluster | None = None
    client: Client | None = None
    # a lost scheduler or worker is reported as one line (SweepError, the summary's rows), not
    # as the client's log of tracebacks
    logs = {name: logging.getLogger(name) for name in ("distributed", "distributed.client")}
    levels = {name: lg.level for name, lg in logs.items()}
    logs["distributed"].setLevel(logging.ERROR)
    logs["distributed.client"].setLevel(logging.CRITICAL)
    try:
        if opts.scheduler:
            try:
                client = Client(opts.scheduler, timeout=opts.connect_timeout_s)
            except (OSError, TimeoutError) as exc:
                raise SweepError(
                    f"--scheduler {opts.scheduler}: no Dask scheduler answered within "
                    f"{opts.connect_timeout_s:g} s ({exc}); start one with 'dask scheduler' "
                    "and workers with 'dask worker ADDRESS'"
                ) from None
            try:
                client.wait_for_workers(1, timeout=opts.connect_timeout_s)
            except TimeoutError:
                raise SweepError(
                    f"--scheduler {opts.scheduler}: no worker joined within "
                    f"{opts.connect_timeout_s:g} s; start some with 'dask worker "
                    f"{opts.scheduler}'"
                ) from None
            try:
                client.run(worker_info)
            except Exception as exc:
                raise SweepError(
                    f"--scheduler {opts.scheduler}: a worker cannot run rti-nmpc ({exc}); "
                    "install the same rti-nmpc with its [sweep] extra on every worker"
                ) from None
            n = len(client.scheduler_info(n_workers=-1)["workers"])
        else:
            n = opts.workers or default_workers()
            # the worker processes start with Ctrl-C ignored (inherited), so that a Ctrl-C in
            # the terminal stops this process, which writes its rows and then closes them
            old = _ignore_sigint()
            try:
                cluster = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address="127.0.0.1:0",
                    silence_logs=logging.ERROR,
                )
            finally:
                _restore_sigint(old)
            client = Client(cluster, timeout=opts.connect_timeout_s)
        yield client, n
    finally:
        try:
            if client is not None:
                client.close(timeout=10)
            if cluster is not None:
                cluster.close(timeout=20)
        finally:
            for name, lg in logs.items():
                lg.setLevel(levels[name])


def _id_rows(sweep: Sweep, done: set[tuple[int, str]]) -> Iterator[tuple[TaskRow, dict[str, Any]]]:
    types = sweep.param_types()
    for p in sweep.iter_points():
        ids_base: dict[str, Any] = {
            "run": p.run,
            "scenario": sweep.scenarios[p.scenario].label,
            "replicate": p.replicate,
        }
        vals = dict(p.values)
        for k, kind in types.items():
            ids_base[k] = column_value(vals[k], kind)
        for ci, ctrl in enumerate(sweep.controllers):
            if (p.run, ctrl.name) in done:
                continue
            keys = tuple(sweep.keys_for(p, ctrl))
            seed = [v for k, v in keys if k == "plant.seed"][-1]
            ids = {**ids_base, "controller": ctrl.name, "seed": int(seed)}
            yield (p.run, ci, p.scenario, keys), ids


def _failed_rows(ids: Sequence[dict[str, Any]], status: str, error: str) -> list[dict[str, Any]]:
    out = []
    for i in ids:
        r: dict[str, Any] = {n: None for n, _ in METRIC_COLUMNS + TIMING_COLUMNS}
        r.update(i)
        r.update(status=status, error=error, success=False)
        out.append(r)
    return out


def execute(
    sweep: Sweep,
    store: ResultStore,
    opts: ExecOptions,
    client: Client | None = None,
    on_rows: Callable[[int], None] | None = None,
) -> ExecStats:
    """Run the rows of ``sweep`` that ``store`` does not hold yet; returns what it did.

    ``client``: an existing client (else one is made from ``opts``); ``on_rows(n)`` is called
    with the number of rows done in this execution after each task. Ctrl-C writes what is done
    and raises :class:`SweepInterrupted`."""
    stats = ExecStats(rows_total=sweep.n_rows)
    done = store.done_keys()
    stats.rows_skipped = len(done)
    todo = sweep.n_rows - len(done)
    if todo <= 0:
        return stats
    t0 = time.perf_counter()
    if client is None:
        with dask_client(opts) as (cl, n):
            stats.startup_s = time.perf_counter() - t0
            return _execute(sweep, store, opts, cl, n, done, todo, stats, on_rows)
    n = len(client.scheduler_info(n_workers=-1)["workers"])
    return _execute(sweep, store, opts, client, n, done, todo, stats, on_rows)


def _execute(
    sweep: Sweep,
    store: ResultStore,
    opts: ExecOptions,
    client: Client,
    n_workers: int,
    done: set[tuple[int, str]],
    todo: int,
    stats: ExecStats,
    on_rows: Callable[[int], None] | None,
) -> ExecStats:
    stats.workers = n_workers
    t_warm = time.perf_counter()
    client.register_plugin(WarmKernels(sweep), name=f"rti-nmpc-warm-{sweep.fingerprint()}")
    stats.warm_s = time.perf_counter() - t_warm
    return _Execution(sweep, store, opts, client, n_workers, done, todo, stats, on_rows).run()


def _connection_lost(why: str) -> SweepError:
    return SweepError(
        f"lost the connection to the Dask scheduler ({why}); the rows done are kept: "
        "continue with --resume"
    )


class _Execution:
    """One execution of a sweep on a client: a window of batches in flight (about two per
    worker), each result merged with its rows' ids and added to the store as it comes."""

    def __init__(
        self,
        sweep: Sweep,
        store: ResultStore,
        opts: ExecOptions,
        client: Client,
        n_workers: int,
        done: set[tuple[int, str]],
        todo: int,
        stats: ExecStats,
        on_rows: Callable[[int], None] | None,
    ) -> None:
        self.sweep, self.store, self.opts, self.client = sweep, store, opts, client
        self.n_workers, self.stats, self.on_rows = n_workers, stats, on_rows
        self.rows = _id_rows(sweep, done)
        self.window = max(2, 2 * n_workers)
        self.pending: set[Future] = set()
        self.ids_of: dict[str, list[dict[str, Any]]] = {}
        self.left = todo
        self.bar: Any = None
        # keys unique per execution: a key of an earlier execution (e.g. a task Dask gave up
        # on) may still be known to the scheduler, which would hand back its old result
        self.token = f"{sweep.fingerprint()[:8]}-{uuid.uuid4().hex[:8]}"

    def _next_batch(self) -> list[tuple[TaskRow, dict[str, Any]]]:
        n = self.n_workers
        size = self.opts.batch_size or max(1, min(MAX_BATCH, math.ceil(self.left / (8 * n))))
        batch = []
        for _ in range(size):
            nxt = next(self.rows, None)
            if nxt is None:
                break
            batch.append(nxt)
        return batch

    def submit_more(self) -> None:
        """Fill the window with batches (smaller towards the end, unless --batch-size)."""
        while len(self.pending) < self.window and self.left > 0:
            batch = self._next_batch()
            if not batch:
                self.left = 0
                return
            self.left -= len(batch)
            fut = self.client.submit(
                run_batch,
                [t for t, _ in batch],
                bases=self.sweep.scenarios,
                retries=self.opts.retries,
                pure=False,
                key=f"rti-nmpc-sweep-{self.token}-{self.stats.tasks}",
            )
            self.stats.tasks += 1
            self.ids_of[str(fut.key)] = [i for _, i in batch]
            self.pending.add(fut)

    def wait_some(self) -> list[Future]:
        """The futures done, within --stall-timeout (else SweepError)."""
        try:
            return list(
                wait(
                    list(self.pending),
                    timeout=self.opts.stall_timeout_s,
                    return_when="FIRST_COMPLETED",
                ).done
            )
        except TimeoutError:
            raise SweepError(
                f"no result for {self.opts.stall_timeout_s:g} s (--stall-timeout): are the "
                "workers alive? The rows done are kept; continue with --resume"
            ) from None

    def _finished_rows(self, fut: Future, ids: list[dict[str, Any]]) -> list[dict[str, Any]]:
        by_key = {(i["run"], i["controller"]): i for i in ids}
        out = []
        for r in fut.result(timeout=self.opts.stall_timeout_s):
            ctrl = self.sweep.controllers[r.pop("controller_index")].name
            out.append({**by_key[(r["run"], ctrl)], **r})
            self.stats.run_time_s += float(r.get("run_time_s") or 0.0)
            if r.get("status") != "ok":
                self.stats.rows_error += 1
        return out

    def _error_rows(self, fut: Future, ids: list[dict[str, Any]]) -> list[dict[str, Any]]:
        from distributed.scheduler import KilledWorker

        exc = fut.exception()
        lost = isinstance(exc, KilledWorker)
        text = " ".join(f"{type(exc).__name__}: {exc}".split())
        out = _failed_rows(ids, "lost" if lost else "error", text)
        if lost:
            self.stats.rows_lost += len(out)
        else:
            self.stats.rows_error += len(out)
        return out

    def collect(self, fut: Future) -> None:
        """The rows of a done future into the store (a lost result is computed again)."""
        if fut.status in ("lost", "pending"):
            # its result was on a worker that died before we fetched it: the scheduler
            # computes it again (we still hold the future); keep waiting
            return
        self.pending.discard(fut)
        ids = self.ids_of.pop(str(fut.key))
        if fut.status == "finished":
            out = self._finished_rows(fut, ids)
        elif fut.status == "error":
            out = self._error_rows(fut, ids)
        elif fut.status == "cancelled" and self.client.status != "running":
            # the client cancels its futures when the scheduler goes away; that can come
            # before the closed connection itself is seen
            raise _connection_lost("the client cancelled the tasks")
        else:
            raise SweepError(
                f"a task was {fut.status} (the scheduler lost it); the rows done are "
                "kept: continue with --resume"
            )
        fut.release()
        self.store.add(out)
        self.stats.rows_run += len(out)
        if self.bar is not None:
            self.bar.update(len(out))
        if self.on_rows is not None:
            self.on_rows(self.stats.rows_run)

    def _loop(self) -> None:
        self.submit_more()
        while self.pending:
            for fut in self.wait_some():
                self.collect(fut)
            self.submit_more()

    def run(self) -> ExecStats:
        """Run every row; Ctrl-C: SweepInterrupted; the rows that came are always kept."""
        stats, store = self.stats, self.store
        self.bar = _progress(self.opts, self.left, self.sweep.name)
        t_start = time.perf_counter()
        try:
            self._loop()
            stats.wall_s = time.perf_counter() - t_start
            store.flush()
        except KeyboardInterrupt:
            stats.wall_s = time.perf_counter() - t_start
            store.flush()
            if self.pending:
                self.client.cancel(list(self.pending))
            raise SweepInterrupted(stats) from None
        except (CancelledError, CommClosedError) as exc:  # the scheduler went away
            store.flush()
            raise _connection_lost(type(exc).__name__) from None
        except BaseException:
            store.flush()  # whatever stopped the sweep, the rows that came are kept
            raise
        finally:
            if self.bar is not None:
                self.bar.close()
        return stats


def _progress(opts: ExecOptions, total: int, name: str) -> Any:
    if not opts.progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None
    return tqdm(
        total=total, unit="run", desc=name, dynamic_ncols=True, smoothing=0.05, disable=None
    )
