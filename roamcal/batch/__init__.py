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

Exit code of a batch: 2 when any log failed (bad input), else 1 when any gate failed, else 0.
"""

from __future__ import annotations

import time
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

from roamcal.batch.errors import BatchError, one_line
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
from roamcal.fsutil import writable_folder_problem


def _check_out_dir(out_dir: Path, force: bool) -> None:
    """Make the output folder (BatchError if a file, unmakeable, or an earlier batch's)."""
    problem = writable_folder_problem(out_dir)
    if problem is not None:
        raise BatchError(f"--out {out_dir}: {problem}; give --out a folder you can write to")
    if (out_dir / SUMMARY_FILE).exists() and not force:
        raise BatchError(f"{out_dir} already holds an earlier batch ({SUMMARY_FILE}); pass "
                         f"--force to replace its logs' outputs, or --out a new folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise BatchError(f"{out_dir}: cannot make the output folder ({one_line(err)})") from None


def run_batch(opts: BatchOptions, observer: Observer | None = None) -> BatchOutcome:
    """Run every log, check gates, write summary.json/.csv (and JUnit); return the outcome."""
    obs = observer or Quiet()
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
    records = [record(by_stem[j.stem], j, opts.gates) for j in jobs]
    outcome = BatchOutcome(records, [g.name for g in opts.gates], started,
                           time.perf_counter() - tic, None if opts.scheduler else n_jobs,
                           opts.scheduler, opts.track)
    write_summary(opts.out_dir, outcome)
    if opts.junit is not None:
        write_junit(opts.junit, outcome)
    return outcome


__all__ = ["BatchError", "BatchOptions", "BatchOutcome", "GateError", "LogJob", "LogRecord",
           "LogResult", "Observer", "Runner", "calibrate_runner", "describe", "expand_logs",
           "parse_gates", "run_batch", "run_log", "track_runner", "unique_stems"]
