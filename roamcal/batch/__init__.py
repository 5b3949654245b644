"""Calibrate (or track) many logs in parallel, on local processes or a Dask cluster; check gates.

The modules, in the order a batch runs:

* ``plan``: logs (folders and URL patterns expanded) → one job per log, each with its folder
  ``DIR/<log-stem>/``;
* ``workers``: one log in one process: calibrate or track it, never raise, so one failing,
  malformed or crashing log never stops the others;
* ``executors``: the local process pool or the Dask cluster, reporting progress to an
  :class:`Observer` the caller passes (the CLI's is a progress bar);
* ``outcome``: each log's output files read back and checked by ``gates``;
* ``summary`` (summary.json, summary.csv) and ``junit`` (the JUnit XML).

Gates, summary and JUnit are built from the per-log output files, so a local run and a Dask run
give the same verdicts. This package reads what calibrate and track write and nothing below it
imports it.

Exit code of a batch: 2 when any log failed (bad input) or timed out, else 1 when any gate
failed, else 0. The output folder is locked while a batch runs (``.roamcal.lock``), and
summary.json is rewritten after every finished log, so it always agrees with the log folders.
"""

from __future__ import annotations

import time
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

from roamcal.batch.errors import BatchError
from roamcal.batch.executors import (
    Observer,
    Quiet,
    default_jobs,
    run_dask,
    run_local,
    scheduler_address,
)
from roamcal.batch.gates import GateError, parse_gates
from roamcal.batch.junit import write_junit
from roamcal.batch.outcome import BatchOutcome, LogRecord, describe, record
from roamcal.batch.plan import BatchOptions, LogJob, Runner, expand_logs, plan, unique_stems
from roamcal.batch.summary import SUMMARY_FILE, write_summary
from roamcal.batch.workers import LogResult, calibrate_runner, run_log, track_runner
from roamcal.fsutil import folder_lock, require_writable_folder


def _check_out_dir(out_dir: Path, force: bool) -> None:
    """Refuse an output folder that holds an earlier batch (BatchError), unless ``force``.

    Checked under the folder's lock: a batch still running there is reported as that.
    """
    if (out_dir / SUMMARY_FILE).exists() and not force:
        raise BatchError(f"{out_dir} already holds an earlier batch ({SUMMARY_FILE}); pass "
                         f"--force to replace its logs' outputs, or --out a new folder")


class _Recorder:
    """Observer that records each finished log and rewrites the summary after it.

    summary.json then always agrees with the log folders: a killed batch leaves the logs that
    finished listed with their results, the others as pending (``complete: false``).
    """

    def __init__(self, opts: BatchOptions, jobs: list[LogJob], inner: Observer,
                 outcome: BatchOutcome) -> None:
        self.opts, self.inner, self.outcome = opts, inner, outcome
        self.jobs = {j.stem: j for j in jobs}
        self.order = [j.stem for j in jobs]
        self.done: dict[str, LogRecord] = {}
        self.tic = time.perf_counter()

    def start(self, total: int) -> None:
        """Write the all-pending summary, then pass on."""
        self.write()
        self.inner.start(total)

    def running(self, count: int) -> None:
        """Pass on."""
        self.inner.running(count)

    def finished(self, result: LogResult) -> None:
        """Record the log (store shipped files, check gates), rewrite the summary, pass on."""
        self.done[result.stem] = record(result, self.jobs[result.stem], self.opts.gates)
        self.write()
        self.inner.finished(result)

    def write(self) -> None:
        """Rewrite summary.json/.csv with the logs finished so far."""
        self.outcome.records = [self.done[s] for s in self.order if s in self.done]
        self.outcome.pending = [self.jobs[s] for s in self.order if s not in self.done]
        self.outcome.duration_s = time.perf_counter() - self.tic
        write_summary(self.opts.out_dir, self.outcome)


def run_batch(opts: BatchOptions, observer: Observer | None = None) -> BatchOutcome:
    """Run every log, check gates, write summary.json/.csv (and JUnit); return the outcome.

    The output folder is locked for the whole batch (a second batch into it is refused at
    once) and the summary is rewritten after every finished log.
    """
    obs = observer or Quiet()
    if not opts.logs:
        raise BatchError("no logs given; name one or more LOG files")
    if opts.timeout_s is not None and opts.scheduler:
        raise BatchError("--timeout-per-log works on local processes only: a Dask task cannot "
                         "be stopped once it runs; drop --scheduler or --timeout-per-log")
    if opts.timeout_s is not None and not opts.timeout_s > 0:
        raise BatchError(f"--timeout-per-log {opts.timeout_s:g}: give a number of seconds "
                         f"above 0")
    if opts.scheduler:
        opts = replace(opts, scheduler=scheduler_address(opts.scheduler))
    require_writable_folder(opts.out_dir)
    with folder_lock(opts.out_dir):
        _check_out_dir(opts.out_dir, opts.force)
        return _run_locked(opts, obs)


def _run_locked(opts: BatchOptions, obs: Observer) -> BatchOutcome:
    """Plan and run the batch in its locked folder; write the summaries and JUnit."""
    opts = replace(opts, logs=tuple(expand_logs(opts.logs)))
    jobs = plan(opts)
    n_jobs = min(opts.jobs or default_jobs(), len(jobs))
    outcome = BatchOutcome([], [g.name for g in opts.gates], datetime.now(UTC), 0.0,
                           None if opts.scheduler else n_jobs, opts.scheduler, opts.track,
                           timeout_s=opts.timeout_s)
    recorder = _Recorder(opts, jobs, obs, outcome)
    recorder.start(len(jobs))
    if opts.scheduler:
        run_dask(jobs, opts.scheduler, recorder)
    else:
        run_local(jobs, n_jobs, recorder, timeout_s=opts.timeout_s)
    recorder.write()
    if opts.junit is not None:
        write_junit(opts.junit, outcome)
    return outcome


__all__ = ["BatchError", "BatchOptions", "BatchOutcome", "GateError", "LogJob", "LogRecord",
           "LogResult", "Observer", "Runner", "calibrate_runner", "describe", "expand_logs",
           "parse_gates", "run_batch", "run_log", "track_runner", "unique_stems"]
