"""Run a batch's jobs on a local process pool or a Dask cluster, reporting progress to a hook.

Both survive a dying worker: only the log that kills its process (or its Dask worker) fails,
the others run on.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import re
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from roamcal.batch.errors import BatchError, one_line
from roamcal.batch.plan import LogJob
from roamcal.batch.workers import LogResult, died, run_log

#: Seconds to wait for a Dask scheduler to answer.
SCHEDULER_TIMEOUT_S = 15.0

#: Modules the forkserver imports once, so each worker starts with them loaded (a module
#: that cannot be imported is skipped by the forkserver).
PRELOAD = ("roamcal.batch.workers", "roamcal.pipeline", "roamcal.vehicle.calibrate",
           "roamcal.attitude", "roamcal.io.mcap", "roamcal.io.ros1", "roamcal.io.ros2",
           "roamcal.report.calibration", "roamcal.report.residuals",
           "roamcal.report.trajectory", "roamcal.report.html", "roamcal.report.plots",
           "matplotlib.figure", "matplotlib.backends.backend_agg")

#: Thread-count variables of the BLAS/OpenMP libraries numpy, scipy and GTSAM load.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

_DIED = ("the worker process died while running this log (killed, e.g. out of memory, or "
         "crashed in native code); run `roamcal calibrate` on it alone to see why")
_ADDRESS = re.compile(r"^(?:(?P<proto>[a-z]+)://)?(?P<host>\[[0-9a-fA-F:]+\]|[^:/\s]+):"
                      r"(?P<port>\d{1,5})/?$")


class Observer(Protocol):
    """Progress hook: told the total, how many logs run now, and each finished log."""

    def start(self, total: int) -> None: ...

    def running(self, count: int) -> None: ...

    def finished(self, result: LogResult) -> None: ...


class Quiet:
    """An observer that shows nothing."""

    def start(self, total: int) -> None:
        """Ignore."""

    def running(self, count: int) -> None:
        """Ignore."""

    def finished(self, result: LogResult) -> None:
        """Ignore."""


# ----------------------------------------------------------------------------- local processes


def default_jobs() -> int:
    """Return the number of cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def limit_threads(n_jobs: int) -> None:
    """Give each of n_jobs worker processes its share of the cores for BLAS threads.

    Measured on 2 cores: OpenBLAS's own threads in two concurrent solves more than doubled each
    log's time (its threads spin while waiting), so --jobs 2 ran slower than --jobs 1. Workers
    inherit the environment when the forkserver starts; variables the user set are kept.
    """
    share = str(max(1, default_jobs() // max(1, n_jobs)))
    for var in THREAD_VARS:
        os.environ.setdefault(var, share)


def _context() -> mp.context.BaseContext:
    """Return a forkserver context with roamcal preloaded (safe with threads, cheap per task)."""
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(PRELOAD))
    return ctx


def _run_solo(job: LogJob, fn: Callable[[LogJob], LogResult]) -> LogResult:
    """Run one suspect job alone in a fresh process: a crash now is its own."""
    tic = time.perf_counter()
    with ProcessPoolExecutor(max_workers=1, mp_context=_context()) as pool:
        try:
            return pool.submit(fn, job).result()
        except BrokenProcessPool:
            return died(job, time.perf_counter() - tic, _DIED)


def _salvage(inflight: dict[Future[LogResult], LogJob],
             done: Callable[[LogResult], None]) -> list[LogJob]:
    """Keep the results that finished before the pool broke; return the other jobs."""
    suspects = []
    for fut, job in inflight.items():
        if fut.done() and fut.exception() is None:
            done(fut.result())
        else:
            suspects.append(job)
    return suspects


def run_local(jobs: Sequence[LogJob], n_jobs: int, observer: Observer,
              fn: Callable[[LogJob], LogResult] = run_log) -> list[LogResult]:
    """Run jobs in a process pool, at most ``n_jobs`` at once; survive dying workers.

    When a worker dies the pool breaks and every log in flight fails with it; those are rerun
    one by one in fresh processes, so only the log that kills its process is reported as such.
    """
    pending = deque(jobs)
    results: list[LogResult] = []
    limit_threads(n_jobs)

    def done(result: LogResult) -> None:
        results.append(result)
        observer.finished(result)

    while pending:
        suspects: list[LogJob] = []
        pool = ProcessPoolExecutor(max_workers=n_jobs, mp_context=_context())
        inflight: dict[Future[LogResult], LogJob] = {}
        try:
            while (pending or inflight) and not suspects:
                while pending and len(inflight) < n_jobs:
                    job = pending.popleft()
                    inflight[pool.submit(fn, job)] = job
                observer.running(len(inflight))
                finished, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for fut in finished:
                    try:
                        result = fut.result()
                    except BrokenProcessPool:
                        suspects = _salvage(inflight, done)
                        break
                    del inflight[fut]
                    done(result)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        for job in suspects:
            observer.running(1)
            done(_run_solo(job, fn))
    observer.running(0)
    return results


# ----------------------------------------------------------------------------- Dask


def scheduler_address(text: str) -> str:
    """Return a Dask scheduler address as ``proto://host:port`` (BatchError if malformed)."""
    m = _ADDRESS.match(text.strip())
    if m is None or not 0 < int(m["port"]) < 65536:
        raise BatchError(f"--scheduler {text!r}: expected tcp://HOST:PORT, e.g. "
                         f"tcp://10.0.0.5:8786")
    return f"{m['proto'] or 'tcp'}://{m['host']}:{int(m['port'])}"


def _dask_client(address: str) -> Any:
    """Connect to a Dask scheduler (BatchError with what to do when that fails)."""
    try:
        from distributed import Client  # optional: the [cluster] extra
    except ImportError:
        raise BatchError("--scheduler needs dask.distributed: pip install 'roamcal[cluster]'"
                         ) from None
    try:
        return Client(address, timeout=f"{SCHEDULER_TIMEOUT_S:g}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as err:
        raise BatchError(f"cannot reach the Dask scheduler at {address} ({one_line(err)}); "
                         f"start one with `dask scheduler` and workers with `dask worker "
                         f"{address}`") from None


def run_dask(jobs: Sequence[LogJob], address: str, observer: Observer,
             fn: Callable[[LogJob], LogResult] = run_log) -> list[LogResult]:
    """Run jobs on a Dask cluster; a lost worker fails only the logs it held."""
    from distributed import as_completed

    results: list[LogResult] = []
    tic = time.perf_counter()
    with _dask_client(address) as client:
        token = f"{os.getpid()}-{time.time_ns()}"
        futures = client.map(fn, list(jobs), pure=False,
                             key=[f"roamcal-batch-{j.stem}-{token}" for j in jobs])
        owner = {f.key: j for f, j in zip(futures, jobs, strict=True)}
        slots = max(1, sum(client.nthreads().values()))
        remaining = len(futures)
        observer.running(min(slots, remaining))
        for fut in as_completed(futures, loop=client.loop):
            job = owner[fut.key]
            try:
                result = fut.result()
            except Exception as err:  # KilledWorker, CancelledError, worker-side import errors
                result = died(job, time.perf_counter() - tic,
                              f"Dask worker failed on this log: {type(err).__name__}: "
                              f"{one_line(err)}")
            results.append(result)
            remaining -= 1
            observer.finished(result)
            observer.running(min(slots, remaining))
    return results
