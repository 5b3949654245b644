"""Run a batch's jobs on local processes or a Dask cluster, reporting progress to a hook.

Both survive a dying worker: only the log that kills its process (or its Dask worker) fails,
the others run on. Locally each log runs in its own process, which ``--timeout-per-log`` can
stop; a Dask task cannot be stopped once it runs, so the timeout is local only.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import re
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.connection import wait as mp_wait
from multiprocessing.process import BaseProcess
from typing import Any, Protocol

from roamcal.batch.errors import BatchError, one_line
from roamcal.batch.plan import LogJob
from roamcal.batch.workers import LogResult, died, run_log, timed_out

#: Seconds to wait for a Dask scheduler to answer.
SCHEDULER_TIMEOUT_S = 15.0

#: Modules the forkserver imports once, so each worker starts with them loaded (a module
#: that cannot be imported is skipped by the forkserver).
PRELOAD = ("roamcal.batch.workers", "roamcal.pipeline", "roamcal.vehicle.calibrate",
           "roamcal.attitude", "roamcal.io.mcap", "roamcal.io.ros1", "roamcal.io.ros2",
           "roamcal.report.calibration", "roamcal.report.residuals",
           "roamcal.report.trajectory", "roamcal.report.html", "roamcal.report.plots",
           "matplotlib.figure", "matplotlib.backends.backend_agg")

#: prctl option: the signal a process gets when its parent exits (linux/prctl.h).
_PR_SET_PDEATHSIG = 1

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


@dataclass
class _Slot:
    """One log running in its own process: the process, its result pipe, when it started."""

    job: LogJob
    process: BaseProcess
    conn: Connection
    started: float


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this worker when the forkserver that forked it exits.

    The forkserver exits when the batch process does (SIGKILL included), so a killed batch
    leaves no worker writing into its folders behind it.
    """
    import ctypes
    import signal

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def _child(fn: Callable[[LogJob], LogResult], job: LogJob, conn: Connection) -> None:
    """Run one job in the worker process and send its result back through the pipe."""
    _die_with_parent()
    conn.send(fn(job))
    conn.close()


def _start(ctx: mp.context.BaseContext, fn: Callable[[LogJob], LogResult], job: LogJob
           ) -> _Slot:
    """Start one job in a fresh worker process (forked from the preloaded forkserver)."""
    recv, send = ctx.Pipe(duplex=False)
    process = ctx.Process(target=_child, args=(fn, job, send), daemon=True,  # type: ignore[attr-defined]
                          name=f"roamcal-batch-{job.stem}")
    process.start()
    send.close()  # the child holds the other end: EOF on recv means it died
    return _Slot(job, process, recv, time.perf_counter())


def _stop(process: BaseProcess) -> None:
    """Stop a worker process: SIGTERM, then SIGKILL if it is still there after a second."""
    process.terminate()
    process.join(1.0)
    if process.is_alive():
        process.kill()
        process.join()


def _collect(slot: _Slot, timeout_s: float | None, now: float) -> LogResult | None:
    """Return the slot's result if it finished, died or ran out of time; None while it runs."""
    seconds = now - slot.started
    if slot.conn.poll():
        try:
            result: LogResult = slot.conn.recv()
        except (EOFError, OSError):
            result = died(slot.job, seconds, _DIED)
        slot.process.join()
        return result
    if not slot.process.is_alive():
        return died(slot.job, seconds, _DIED)
    if timeout_s is not None and seconds > timeout_s:
        _stop(slot.process)
        return timed_out(slot.job, seconds, timeout_s)
    return None


def run_local(jobs: Sequence[LogJob], n_jobs: int, observer: Observer,
              fn: Callable[[LogJob], LogResult] = run_log,
              timeout_s: float | None = None) -> list[LogResult]:
    """Run each job in its own worker process, at most ``n_jobs`` at once.

    A process per log (forked from a forkserver that has roamcal imported, so starting one
    costs milliseconds) is what lets one log be stopped: a log running longer than
    ``timeout_s`` has its process terminated (SIGTERM, then SIGKILL: native GTSAM code is
    stopped too) and is reported as timed out. A pool's workers could not be stopped one at a
    time, and a thread cannot be stopped at all. A log whose process dies fails alone.
    """
    ctx = _context()
    pending = deque(jobs)
    running: list[_Slot] = []
    results: list[LogResult] = []
    limit_threads(n_jobs)
    try:
        while pending or running:
            while pending and len(running) < n_jobs:
                running.append(_start(ctx, fn, pending.popleft()))
            observer.running(len(running))
            now = time.perf_counter()
            wait_s = None if timeout_s is None else max(
                0.0, min(s.started + timeout_s - now for s in running)) + 0.01
            mp_wait([w for s in running for w in (s.conn, s.process.sentinel)], wait_s)
            now = time.perf_counter()
            for slot in list(running):
                result = _collect(slot, timeout_s, now)
                if result is not None:
                    running.remove(slot)
                    slot.conn.close()
                    results.append(result)
                    observer.finished(result)
    finally:
        for slot in running:  # interrupted (Ctrl-C): stop what still runs
            _stop(slot.process)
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
    if not address.startswith(("tcp://", "tls://")):
        raise BatchError(f"--scheduler {address}: roamcal connects to a scheduler over tcp:// "
                         f"(or tls:// with Dask's TLS settings), not {address.split(':')[0]}://")
    if address.startswith("tls://"):
        from distributed.security import Security

        if Security().get_connection_args("client").get("ssl_context") is None:
            raise BatchError(f"--scheduler {address}: tls:// needs Dask's TLS settings "
                             f"(distributed.comm.tls.ca-file, .client.cert, .client.key); set "
                             f"them, or use tcp://")
    try:
        return Client(address, timeout=f"{SCHEDULER_TIMEOUT_S:g}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError, TypeError) as err:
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
