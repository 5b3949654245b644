"""Calibrate many logs in parallel (local processes or a Dask cluster), then check gates.

Each log runs the same per-log function, :func:`run_log`, in its own worker process: it calls
the calibrate pipeline into ``DIR/<log-stem>/`` and never raises, so one failing, malformed or
crashing log never stops the others. Summary, gates and JUnit are built afterwards from the
per-log output files, so a local run and a Dask run give the same verdicts. Dask workers write
into a temporary folder and ship the files back; the client writes them under ``DIR``, so the
workers need to see the logs (shared path or an fsspec URL) but not ``DIR``.

Exit code of a batch: 2 when any log failed (bad input), else 1 when any gate failed, else 0.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing as mp
import os
import re
import socket
import tempfile
import time
import traceback
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path, PurePosixPath
from typing import Any, Protocol

import yaml

from roamcal import __version__
from roamcal.config import Config
from roamcal.errors import LogReadError, RoamcalError
from roamcal.fsutil import atomic_write_bytes
from roamcal.gates import Drift, GateResult, Rule, check
from roamcal.report import CALIBRATION_FILE, OUTPUT_FILES, RESIDUALS_FILE

SUMMARY_FILE = "summary.json"
TRACK_FILES = ("track.json", "trajectory_causal.csv", "trajectory_causal.tum")

#: Seconds to wait for a Dask scheduler to answer.
SCHEDULER_TIMEOUT_S = 15.0

#: Runs one log into a folder: (local log path, config, output folder) -> message count or None.
Runner = Callable[[Path, Config, Path], "int | None"]


class BatchError(RoamcalError):
    """The batch as a whole cannot run (no scheduler, output folder unusable), or logs failed."""


@dataclass(frozen=True)
class LogJob:
    """One log to run: where the worker reads it, its folder name, and the config to use."""

    log: str  # as the user named it (for summaries)
    source: str  # what the worker reads: an absolute path, or an fsspec URL (s3://, gs://, ...)
    stem: str  # folder name under DIR (unique within the batch)
    out_dir: str  # DIR/<stem> as the client sees it
    config: Config
    ship: bool = False  # write into a temporary folder and return the files (Dask)
    runner: Runner | None = None  # None: roamcal.pipeline's calibrate (a seam for tests)


@dataclass(frozen=True)
class LogResult:
    """What one log's run returned: status, timing, error line, and shipped files if any."""

    log: str
    stem: str
    ok: bool
    duration_s: float
    error: str = ""  # one line, for the summary and JUnit
    error_type: str = ""  # RoamcalError subclass name, or "crash" for an unexpected failure
    detail: str = ""  # traceback of an unexpected failure (JUnit body, summary.json)
    messages: int | None = None
    host: str = ""
    files: dict[str, bytes] | None = None

    @property
    def exit_code(self) -> int:
        """Return this log's exit status: 0 ran, 2 bad input or crash."""
        return 0 if self.ok else 2


@dataclass(frozen=True)
class BatchOptions:
    """Everything a batch run needs (the CLI's options, validated)."""

    logs: tuple[str, ...]
    config: Config
    out_dir: Path
    jobs: int | None = None  # None: the machine's cores
    scheduler: str | None = None  # tcp://HOST:PORT of a Dask scheduler
    gates: tuple[Rule | Drift, ...] = ()
    junit: Path | None = None
    force: bool = False  # replace an earlier batch's outputs in out_dir
    track: bool = False  # track with a known calibration (config from tracking_config)
    runner: Runner | None = None


@dataclass
class LogRecord:
    """A finished log with what its output files say and its gate verdicts."""

    result: LogResult
    outputs: dict[str, Any] = field(default_factory=dict)
    gates: list[GateResult] = field(default_factory=list)

    @property
    def gates_failed(self) -> int:
        """Return how many gates failed on this log."""
        return sum(not g.passed for g in self.gates)


@dataclass
class BatchOutcome:
    """The whole run: one record per log (input order), gates, timing and the exit code."""

    records: list[LogRecord]
    gate_names: list[str]
    started: datetime
    duration_s: float
    jobs: int | None  # local processes; None on a Dask cluster
    scheduler: str | None
    track: bool = False

    @property
    def mode(self) -> str:
        """Return what ran on each log: ``calibrate`` or ``track``."""
        return "track" if self.track else "calibrate"

    @property
    def failed(self) -> list[LogRecord]:
        """Return the logs that did not run."""
        return [r for r in self.records if not r.result.ok]

    @property
    def gate_failures(self) -> list[GateResult]:
        """Return every failed gate verdict."""
        return [g for r in self.records for g in r.gates if not g.passed]

    @property
    def exit_code(self) -> int:
        """Return 2 if any log failed, else 1 if any gate failed, else 0."""
        if self.failed:
            return 2
        return 1 if self.gate_failures else 0


class Observer(Protocol):
    """Progress hook: told the total, how many logs run now, and each finished log."""

    def start(self, total: int) -> None: ...

    def running(self, count: int) -> None: ...

    def finished(self, result: LogResult) -> None: ...


class _Quiet:
    """An observer that shows nothing."""

    def start(self, total: int) -> None:
        """Ignore."""

    def running(self, count: int) -> None:
        """Ignore."""

    def finished(self, result: LogResult) -> None:
        """Ignore."""


# ----------------------------------------------------------------------------- planning


def is_url(log: str) -> bool:
    """Return True for an fsspec URL (``proto://...``) other than a plain local path."""
    return "://" in log and not log.startswith("file://")


def log_stem(log: str) -> str:
    """Return a log's folder name: its file stem (a ROS 2 bag folder's name)."""
    path = log.removeprefix("file://")
    pure = PurePosixPath(path.split("://", 1)[-1].rstrip("/")) if is_url(log) else Path(path)
    stem = pure.stem if pure.suffix.lower() in (".mcap", ".bag", ".db3", ".csv") else pure.name
    return stem or "log"


def _parent_name(log: str) -> str:
    """Return the name of the folder holding a log (to tell same-named logs apart)."""
    path = log.removeprefix("file://").rstrip("/")
    parent = PurePosixPath(path.split("://", 1)[-1]).parent if is_url(log) else \
        Path(path).resolve().parent
    return parent.name or "root"


def _suffix(log: str) -> str:
    """Return a log's file type for names (``mcap``, ``bag``; empty for folders)."""
    return PurePosixPath(log.rstrip("/")).suffix.lstrip(".").lower()


def unique_stems(logs: Sequence[str]) -> list[str]:
    """Return one distinct folder name per log.

    The stem when it is unique, else ``<parent>_<stem>``, else ``<parent>_<stem>_<type>`` (a
    drive recorded as both .mcap and .bag), else a ``-N`` suffix.
    """
    names = [log_stem(x) for x in logs]
    for widen in (lambda x, s: f"{_parent_name(x)}_{s}",
                  lambda x, s: f"{s}_{_suffix(x)}" if _suffix(x) else s):
        counts = Counter(names)
        names = [widen(x, s) if counts[s] > 1 else s for x, s in zip(logs, names, strict=True)]
    seen: Counter[str] = Counter()
    out = []
    for name in names:
        seen[name] += 1
        out.append(name if seen[name] == 1 else f"{name}-{seen[name]}")
    return out


LOG_SUFFIXES = (".mcap", ".bag")
_GLOB = set("*?[")


def _folder_logs(folder: Path) -> list[str]:
    """Return the logs under a folder that is not itself a log, sorted by path.

    MCAP files, ROS 1 bags and ROS 2 bag folders at any depth; a ROS 2 bag folder is one log
    (its storage files inside are not counted again).
    """
    found: list[str] = []
    for here, dirs, files in os.walk(folder):
        keep = []
        for d in sorted(dirs):
            if (Path(here) / d / "metadata.yaml").exists():
                found.append(str(Path(here) / d))
            elif not d.startswith("."):
                keep.append(d)
        dirs[:] = keep
        found += [str(Path(here) / f) for f in files if Path(f).suffix.lower() in LOG_SUFFIXES]
    return sorted(found)


def _url_glob(pattern: str) -> list[str]:
    """Expand a URL pattern with fsspec on this machine (BatchError when nothing matches)."""
    try:
        import fsspec

        fs, path = fsspec.core.url_to_fs(pattern)
        matches = sorted(fs.glob(path))
    except ImportError:
        raise BatchError("log URLs need fsspec: pip install 'roamcal[cluster]'") from None
    except Exception as err:  # back ends raise their own types (credentials, network)
        raise BatchError(f"{pattern}: cannot list it ({type(err).__name__}: {_one_line(err)})"
                         ) from None
    if not matches:
        raise BatchError(f"{pattern}: matches no log")
    proto = pattern.split("://", 1)[0]
    return [m if "://" in m else f"{proto}://{m.lstrip('/')}" for m in matches]


def expand_logs(logs: Sequence[str]) -> list[str]:
    """Expand URL patterns (``s3://bucket/drives/*.mcap``) and folders of logs into logs.

    A folder that is a ROS 2 bag stays one log; any other folder stands for the MCAP files,
    ROS 1 bags and ROS 2 bag folders under it. Plain paths are kept as given, so a
    missing file is reported as that log's failure, not as a usage error.
    """
    out: list[str] = []
    for log in logs:
        if is_url(log) and _GLOB & set(log.split("://", 1)[1]):
            out += _url_glob(log)
            continue
        path = Path(log.removeprefix("file://"))
        if not is_url(log) and path.is_dir() and not (path / "metadata.yaml").exists():
            inner = _folder_logs(path)
            if inner:
                out += inner
                continue
        out.append(log)
    return out


def plan(opts: BatchOptions) -> list[LogJob]:
    """Return one job per log, in input order."""
    ship = opts.scheduler is not None
    runner = opts.runner or (track_runner if opts.track else None)
    return [LogJob(log, log if is_url(log) else str(Path(log.removeprefix("file://")).absolute()),
                   stem, str(opts.out_dir / stem), opts.config, ship, runner)
            for log, stem in zip(opts.logs, unique_stems(opts.logs), strict=True)]


# ----------------------------------------------------------------------------- the per-log job


def _fetch(log: str, tmp: Path) -> Path:
    """Return a local path of the log, downloading an fsspec URL into ``tmp`` first."""
    if not is_url(log):
        return Path(log.removeprefix("file://"))
    try:
        import fsspec

        fs, path = fsspec.core.url_to_fs(log)
        dest = tmp / PurePosixPath(path.rstrip("/")).name
        fs.get(path, str(dest), recursive=bool(fs.isdir(path)))
    except ImportError:
        raise LogReadError(log, "reading a URL needs fsspec: pip install 'roamcal[cluster]'"
                           ) from None
    except Exception as err:  # fsspec back ends raise their own types
        raise LogReadError(log, f"cannot fetch it ({type(err).__name__}: {err})") from None
    return dest


def _default_runner(log: Path, config: Config, out: Path) -> int | None:
    """Run roamcal's calibrate pipeline on one log into ``out``; return its message count."""
    from roamcal import pipeline

    return pipeline.calibrate([log], config, out).messages


def track_runner(log: Path, config: Config, out: Path) -> int | None:
    """Track one log with the calibration already in ``config`` (roamcal.track's batch mode)."""
    from roamcal import track as tk
    from roamcal.io import load_stream

    stream = load_stream([log], config)
    tk.write_outputs(out, tk.track_stream(stream, config, tk.TrackOptions()))
    return stream.n_messages


def _collect(folder: Path) -> dict[str, bytes]:
    """Return every file under ``folder`` keyed by its relative POSIX path."""
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _one_line(err: BaseException) -> str:
    """Return an exception's message as one line."""
    text = " ".join(str(err).split())
    return text or type(err).__name__


def run_log(job: LogJob) -> LogResult:
    """Calibrate one log into its folder; never raise: a failure is a result with its error."""
    tic = time.perf_counter()
    host = socket.gethostname()
    runner = job.runner or _default_runner
    with tempfile.TemporaryDirectory(prefix="roamcal-batch-") as tmp:
        out = Path(tmp) / "out" if job.ship else Path(job.out_dir)
        try:
            messages = runner(_fetch(job.source, Path(tmp)), job.config, out)
            files = _collect(out) if job.ship else None
        except RoamcalError as err:
            return LogResult(job.log, job.stem, False, time.perf_counter() - tic,
                             _one_line(err), type(err).__name__, host=host)
        except Exception as err:  # a bug or an unexpected library error: report, keep going
            return LogResult(job.log, job.stem, False, time.perf_counter() - tic,
                             f"internal error: {type(err).__name__}: {_one_line(err)}", "crash",
                             traceback.format_exc(), host=host)
    return LogResult(job.log, job.stem, True, time.perf_counter() - tic, messages=messages,
                     host=host, files=files)


def _died(job: LogJob, seconds: float, why: str) -> LogResult:
    """Return the result of a log whose worker process or Dask worker died."""
    return LogResult(job.log, job.stem, False, seconds, why, "crash")


# ----------------------------------------------------------------------------- executors


def default_jobs() -> int:
    """Return the number of cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


#: Modules the forkserver imports once, so each worker starts with them loaded.
PRELOAD = ("roamcal.batch", "roamcal.pipeline", "roamcal.solve", "roamcal.attitude",
           "roamcal.io.mcap", "roamcal.io.ros1", "roamcal.io.ros2", "roamcal.report.calibration",
           "roamcal.report.residuals", "roamcal.report.trajectory", "roamcal.report.html",
           "roamcal.report.plots", "matplotlib.figure", "matplotlib.backends.backend_agg")


#: Thread-count variables of the BLAS/OpenMP libraries numpy, scipy and GTSAM load.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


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


_DIED = ("the worker process died while running this log (killed, e.g. out of memory, or "
         "crashed in native code); run `roamcal calibrate` on it alone to see why")


def _run_solo(job: LogJob, fn: Callable[[LogJob], LogResult]) -> LogResult:
    """Run one suspect job alone in a fresh process: a crash now is its own."""
    tic = time.perf_counter()
    with ProcessPoolExecutor(max_workers=1, mp_context=_context()) as pool:
        try:
            return pool.submit(fn, job).result()
        except BrokenProcessPool:
            return _died(job, time.perf_counter() - tic, _DIED)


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


_ADDRESS = re.compile(r"^(?:(?P<proto>[a-z]+)://)?(?P<host>\[[0-9a-fA-F:]+\]|[^:/\s]+):"
                      r"(?P<port>\d{1,5})/?$")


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
        from distributed import Client
    except ImportError:
        raise BatchError("--scheduler needs dask.distributed: pip install 'roamcal[cluster]'"
                         ) from None
    try:
        return Client(address, timeout=f"{SCHEDULER_TIMEOUT_S:g}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as err:
        raise BatchError(f"cannot reach the Dask scheduler at {address} ({_one_line(err)}); "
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
                result = _died(job, time.perf_counter() - tic,
                               f"Dask worker failed on this log: {type(err).__name__}: "
                               f"{_one_line(err)}")
            results.append(result)
            remaining -= 1
            observer.finished(result)
            observer.running(min(slots, remaining))
    return results


# ----------------------------------------------------------------------------- outputs


def load_outputs(folder: Path, track: bool = False) -> dict[str, Any]:
    """Read a log folder's calibration.yaml and residuals.json (ValueError if unreadable).

    A track run writes no calibration.yaml (its calibration was given), only residuals.json.
    """
    out: dict[str, Any] = {}
    cal, res = folder / CALIBRATION_FILE, folder / RESIDUALS_FILE
    try:
        out["calibration"] = {} if track and not cal.exists() else \
            yaml.safe_load(cal.read_text(encoding="utf-8")) or {}
        out["residuals"] = json.loads(res.read_text(encoding="utf-8")) \
            if res.exists() or track else {}
    except (OSError, yaml.YAMLError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read the run's outputs in {folder} ({_one_line(err)})"
                         ) from None
    if not isinstance(out["calibration"], dict):
        raise ValueError(f"{cal}: not a calibration mapping")
    return out


def _store(result: LogResult, folder: Path) -> None:
    """Write the files a Dask worker shipped back into the log's folder."""
    for rel, data in (result.files or {}).items():
        target = folder / PurePosixPath(rel)
        if ".." in PurePosixPath(rel).parts or PurePosixPath(rel).is_absolute():
            raise ValueError(f"refusing shipped file outside the log folder: {rel}")
        atomic_write_bytes(target, data)


def _clear_outputs(folder: Path) -> None:
    """Remove a failed log's output files (an earlier run's, or a half-finished write)."""
    for name in (*OUTPUT_FILES, *TRACK_FILES):
        with contextlib.suppress(FileNotFoundError, IsADirectoryError):
            (folder / name).unlink()


def _record(result: LogResult, job: LogJob, rules: Sequence[Rule | Drift],
            track: bool = False) -> LogRecord:
    """Store shipped files, read the outputs and check the gates of one finished log."""
    folder = Path(job.out_dir)
    if not result.ok:
        _clear_outputs(folder)
        return LogRecord(replace(result, files=None))
    try:
        _store(result, folder)
        outputs = load_outputs(folder, track)
    except (OSError, ValueError) as err:
        bad = replace(result, ok=False, error=_one_line(err), error_type="OutputError",
                      files=None)
        return LogRecord(bad)
    return LogRecord(replace(result, files=None), outputs, check(rules, job.stem, outputs))


def _check_out_dir(out_dir: Path, force: bool) -> None:
    """Make the output folder (BatchError if a file, unmakeable, or an earlier batch's)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise BatchError(f"{out_dir}: exists and is not a folder; give --out a folder")
    if (out_dir / SUMMARY_FILE).exists() and not force:
        raise BatchError(f"{out_dir} already holds an earlier batch ({SUMMARY_FILE}); pass "
                         f"--force to replace its logs' outputs, or --out a new folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise BatchError(f"{out_dir}: cannot make the output folder ({_one_line(err)})") from None


def run_batch(opts: BatchOptions, observer: Observer | None = None) -> BatchOutcome:
    """Run every log, check gates, write summary.json/.csv (and JUnit); return the outcome."""
    from roamcal.report import junit, summary

    obs = observer or _Quiet()
    if not opts.logs:
        raise BatchError("no logs given; name one or more LOG files")
    if opts.scheduler:
        opts = replace(opts, scheduler=scheduler_address(opts.scheduler))
    _check_out_dir(opts.out_dir, opts.force)
    opts = replace(opts, logs=tuple(expand_logs(opts.logs)))
    jobs = plan(opts)
    started = datetime.now(UTC)
    tic = time.perf_counter()
    n_jobs = min(opts.jobs or default_jobs(), len(jobs))
    obs.start(len(jobs))
    if opts.scheduler:
        results = run_dask(jobs, opts.scheduler, obs)
    else:
        results = run_local(jobs, n_jobs, obs)
    by_stem = {r.stem: r for r in results}
    records = [_record(by_stem[j.stem], j, opts.gates, opts.track) for j in jobs]
    outcome = BatchOutcome(records, [g.name for g in opts.gates], started,
                           time.perf_counter() - tic, None if opts.scheduler else n_jobs,
                           opts.scheduler, opts.track)
    summary.write_summary(opts.out_dir, outcome)
    if opts.junit is not None:
        junit.write_junit(opts.junit, outcome)
    return outcome


def describe(outcome: BatchOutcome) -> str:
    """Return the one-line verdict of a batch (for the terminal and the CLI's error line)."""
    n = len(outcome.records)
    ok = n - len(outcome.failed)
    parts = [f"{ok} of {n} log(s) ran"]
    if outcome.failed:
        names = ", ".join(r.result.stem for r in outcome.failed)
        parts.append(f"{len(outcome.failed)} failed ({names})")
    if outcome.gate_names:
        bad = outcome.gate_failures
        logs = sorted({g.log for g in bad})
        parts.append(f"{len(bad)} gate check(s) failed on {', '.join(logs)}" if bad
                     else f"all {len(outcome.gate_names)} gate(s) passed")
    return "; ".join(parts) + f" in {outcome.duration_s:.1f} s"


def finite(value: Any) -> float | None:
    """Return a float for JSON/CSV, None for a missing or non-finite number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def metadata() -> Mapping[str, Any]:
    """Return who made a batch: roamcal version and host."""
    return {"roamcal": __version__, "host": socket.gethostname()}


class RichProgress:
    """Show a live progress bar (done, running, failed, time left) and one line per log."""

    def __init__(self, console: Any) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            SpinnerColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.console = console
        self.failed = 0
        self.progress = Progress(
            SpinnerColumn(), TextColumn("calibrating"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[running]} running, {task.fields[failed]} failed"),
            TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(),
            console=console, transient=True, disable=not console.is_terminal)
        self.task = self.progress.add_task("batch", total=0, running=0, failed=0)

    def __enter__(self) -> RichProgress:
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def start(self, total: int) -> None:
        """Set the number of logs."""
        self.progress.update(self.task, total=total)

    def running(self, count: int) -> None:
        """Show how many logs run now."""
        self.progress.update(self.task, running=count)

    def finished(self, result: LogResult) -> None:
        """Print the log's line and advance the bar."""
        from rich.markup import escape

        if result.ok:
            line = f"[green]ok[/]   {escape(result.stem)}  {result.duration_s:.1f} s"
        else:
            self.failed += 1
            line = f"[red]FAIL[/] {escape(result.stem)}: {escape(result.error)}"
        self.progress.console.print(line, soft_wrap=True)
        self.progress.update(self.task, advance=1, failed=self.failed)
