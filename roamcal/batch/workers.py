"""Run one log in a worker process: fetch it, calibrate or track it, never raise.

A local worker writes straight into ``DIR/<stem>/``; a Dask worker (``LogJob.ship``) writes
into a temporary folder and returns the files, so the workers need to see the logs (a shared
path or an fsspec URL) but not ``DIR``.
"""

from __future__ import annotations

import socket
import tempfile
import time
import traceback
from dataclasses import dataclass
from functools import partial
from pathlib import Path, PurePosixPath

from roamcal import pipeline
from roamcal import track as tk
from roamcal.batch.errors import layer_name, one_line
from roamcal.batch.plan import LogJob, is_url
from roamcal.checks import CheckFailure
from roamcal.config import Config
from roamcal.errors import LogReadError, RoamcalError
from roamcal.fsutil import check_log_paths
from roamcal.io import load_stream


@dataclass(frozen=True)
class LogResult:
    """What one log's run returned: status, timing, error line, and shipped files if any."""

    log: str
    stem: str
    ok: bool
    duration_s: float
    error: str = ""  # one line, for the summary and JUnit
    error_type: str = ""  # the error's layer class (LogReadError, ...), or "crash"
    detail: str = ""  # traceback of an unexpected failure (JUnit body, summary.json)
    messages: int | None = None
    host: str = ""
    files: dict[str, bytes] | None = None
    timed_out: bool = False  # stopped by --timeout-per-log


def calibrate_runner(log: Path, config: Config, out: Path, *, accept_checks: bool = False
                     ) -> int | None:
    """Run roamcal's calibrate pipeline on one log into ``out``; return its message count.

    The built-in checks go into its calibration.yaml (failed ones marked accepted or not).
    """
    return pipeline.calibrate([log], config, out, accept_checks=accept_checks).messages


def track_runner(log: Path, config: Config, out: Path, *, accept_checks: bool = False,
                 calibration_path: str | None = None,
                 inherited_checks: tuple[CheckFailure, ...] = ()) -> int | None:
    """Track one log with the calibration already in ``config`` (roamcal.track's batch mode);
    the calibration file's own failed checks carry over, as in ``roamcal track``."""
    stream = load_stream([log], config)
    options = tk.TrackOptions(accept_checks=accept_checks, calibration_path=calibration_path,
                              inherited_checks=inherited_checks)
    tk.write_outputs(out, tk.track_stream(stream, config, options))
    return stream.n_messages


def _fetch(log: str, tmp: Path) -> Path:
    """Return a local path of the log, downloading an fsspec URL into ``tmp`` first."""
    if not is_url(log):
        return Path(log.removeprefix("file://"))
    try:
        import fsspec  # optional: the [cluster] extra

        fs, path = fsspec.core.url_to_fs(log)
        dest = tmp / PurePosixPath(path.rstrip("/")).name
        fs.get(path, str(dest), recursive=bool(fs.isdir(path)))
    except ImportError:
        raise LogReadError(log, "reading a URL needs fsspec: pip install 'roamcal[cluster]'"
                           ) from None
    except Exception as err:  # fsspec back ends raise their own types
        raise LogReadError(log, f"cannot fetch it ({type(err).__name__}: {err})") from None
    return dest


def _collect(folder: Path) -> dict[str, bytes]:
    """Return every file under ``folder`` keyed by its relative POSIX path."""
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def run_log(job: LogJob) -> LogResult:
    """Run one log into its folder; never raise: a failure is a result with its error."""
    tic = time.perf_counter()
    host = socket.gethostname()
    runner = job.runner or (
        partial(track_runner, accept_checks=job.accept_checks,
                calibration_path=job.calibration_path, inherited_checks=job.inherited_checks)
        if job.track else partial(calibrate_runner, accept_checks=job.accept_checks))
    with tempfile.TemporaryDirectory(prefix="roamcal-batch-") as tmp:
        out = Path(tmp) / "out" if job.ship else Path(job.out_dir)
        try:
            local = _fetch(job.source, Path(tmp))
            check_log_paths([local])
            messages = runner(local, job.config, out)
            files = _collect(out) if job.ship else None
        except RoamcalError as err:
            return LogResult(job.log, job.stem, False, time.perf_counter() - tic,
                             one_line(err), layer_name(err), host=host)
        except Exception as err:  # a bug or an unexpected library error: report, keep going
            return LogResult(job.log, job.stem, False, time.perf_counter() - tic,
                             f"internal error: {type(err).__name__}: {one_line(err)}", "crash",
                             traceback.format_exc(), host=host)
    return LogResult(job.log, job.stem, True, time.perf_counter() - tic, messages=messages,
                     host=host, files=files)


def died(job: LogJob, seconds: float, why: str) -> LogResult:
    """Return the result of a log whose worker process or Dask worker died."""
    return LogResult(job.log, job.stem, False, seconds, why, "crash")


def timed_out(job: LogJob, seconds: float, limit_s: float) -> LogResult:
    """Return the result of a log stopped for running longer than ``--timeout-per-log``."""
    return LogResult(job.log, job.stem, False, seconds,
                     f"stopped after {seconds:.1f} s: longer than --timeout-per-log "
                     f"{limit_s:g} s; run `roamcal calibrate` on it alone, or raise the limit",
                     "timeout", timed_out=True)
