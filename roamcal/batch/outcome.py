"""A finished batch: each log's result with what its output files say and its gate verdicts.

Everything here is read back from the files a run left in ``DIR/<stem>/``, so a local run and
a Dask run give the same verdicts.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Any

import yaml

from roamcal.batch.errors import one_line
from roamcal.batch.gates import Drift, GateResult, Rule, check
from roamcal.batch.plan import LogJob
from roamcal.batch.workers import LogResult
from roamcal.checks import entry_subject, failures_from_doc
from roamcal.fsutil import atomic_write_bytes
from roamcal.report import (
    CALIBRATION_FILE,
    OUTPUT_FILES,
    RESIDUALS_FILE,
    TRACK_FILE,
    TRACK_ONLY_FILES,
    clear_debris,
)


@dataclass
class LogRecord:
    """A finished log with what its output files say and its gate verdicts.

    ``checks`` are the built-in quality checks that failed (calibration.yaml's or track.json's
    ``checks.failed`` entries); with ``accepted`` (``--accept-checks``) they are warnings.
    """

    result: LogResult
    outputs: dict[str, Any] = field(default_factory=dict)
    gates: list[GateResult] = field(default_factory=list)
    checks: list[dict[str, Any]] = field(default_factory=list)
    accepted: bool = False

    @property
    def check_verdicts(self) -> list[GateResult]:
        """Return each failed built-in check as a verdict (passed only when accepted)."""
        return [GateResult(self.result.stem, check_name(c), self.accepted,
                           c.get("value") if isinstance(c.get("value"), int | float) else None,
                           f"{check_name(c)}: {c.get('message', '')}"
                           + (" (accepted: --accept-checks)" if self.accepted else ""))
                for c in self.checks]

    @property
    def gates_failed(self) -> int:
        """Return how many gates and built-in checks failed on this log."""
        return sum(not g.passed for g in (*self.gates, *self.check_verdicts))


def check_name(entry: dict[str, Any]) -> str:
    """Return a failed-check entry's name: ``check <check> <sensor.parameter>``."""
    return f"check {entry.get('check', '?')} {entry_subject(entry)}"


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
    pending: list[LogJob] = field(default_factory=list)  # not finished yet (a summary mid-run)
    timeout_s: float | None = None  # --timeout-per-log

    @property
    def mode(self) -> str:
        """Return what ran on each log: ``calibrate`` or ``track``."""
        return "track" if self.track else "calibrate"

    @property
    def failed(self) -> list[LogRecord]:
        """Return the logs that did not run."""
        return [r for r in self.records if not r.result.ok]

    @property
    def complete(self) -> bool:
        """Return True once every log has finished."""
        return not self.pending

    @property
    def gate_failures(self) -> list[GateResult]:
        """Return every failed gate verdict, the built-in checks' included."""
        return [g for r in self.records for g in (*r.gates, *r.check_verdicts) if not g.passed]

    @property
    def exit_code(self) -> int:
        """Return 2 if any log failed, else 1 if any gate failed, else 0."""
        if self.failed:
            return 2
        return 1 if self.gate_failures else 0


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
        if track and (folder / TRACK_FILE).exists():
            out["track"] = json.loads((folder / TRACK_FILE).read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read the run's outputs in {folder} ({one_line(err)})"
                         ) from None
    if not isinstance(out["calibration"], dict):
        raise ValueError(f"{cal}: not a calibration mapping")
    return out


def failed_checks(outputs: dict[str, Any]) -> list[dict[str, Any]]:
    """Return the failed built-in checks a run's files list (track.json's for a track run)."""
    head = outputs.get("track") if isinstance(outputs.get("track"), dict) else \
        outputs.get("calibration")
    return failures_from_doc((head or {}).get("checks"))


def _store(result: LogResult, folder: Path) -> None:
    """Write the files a Dask worker shipped back into the log's folder."""
    for rel, data in (result.files or {}).items():
        target = folder / PurePosixPath(rel)
        if ".." in PurePosixPath(rel).parts or PurePosixPath(rel).is_absolute():
            raise ValueError(f"refusing shipped file outside the log folder: {rel}")
        atomic_write_bytes(target, data)


def _clear_outputs(folder: Path) -> None:
    """Remove a failed log's output files (an earlier run's, or a half-finished write).

    A stopped (timed-out) worker may also have left its staging folder and temporaries.
    """
    names = (*OUTPUT_FILES, *TRACK_ONLY_FILES)
    if folder.is_dir():
        clear_debris(folder, names)
    for name in names:
        with contextlib.suppress(FileNotFoundError, IsADirectoryError):
            (folder / name).unlink()


def record(result: LogResult, job: LogJob, rules: Sequence[Rule | Drift]) -> LogRecord:
    """Store shipped files, read the outputs and check the gates of one finished log."""
    folder = Path(job.out_dir)
    if not result.ok:
        _clear_outputs(folder)
        return LogRecord(replace(result, files=None))
    try:
        _store(result, folder)
        outputs = load_outputs(folder, job.track)
    except (OSError, ValueError) as err:
        bad = replace(result, ok=False, error=one_line(err), error_type="OutputError",
                      files=None)
        return LogRecord(bad)
    return LogRecord(replace(result, files=None), outputs, check(rules, job.stem, outputs),
                     failed_checks(outputs), job.accept_checks)


def describe(outcome: BatchOutcome) -> str:
    """Return the one-line verdict of a batch (for the terminal and the CLI's error line)."""
    n = len(outcome.records)
    ok = n - len(outcome.failed)
    parts = [f"{ok} of {n} log(s) ran"]
    stopped = [r.result.stem for r in outcome.failed if r.result.timed_out]
    failed = [r.result.stem for r in outcome.failed if not r.result.timed_out]
    if failed:
        parts.append(f"{len(failed)} failed ({', '.join(failed)})")
    if stopped:
        parts.append(f"{len(stopped)} timed out after {outcome.timeout_s:g} s "
                     f"({', '.join(stopped)})")
    checks = [g for r in outcome.records for g in r.check_verdicts]
    if checks:
        logs = sorted({g.log for g in checks})
        word = "accepted as warnings" if all(g.passed for g in checks) else "failed"
        parts.append(f"{len(checks)} built-in check(s) {word} on {', '.join(logs)}")
    if outcome.gate_names:
        bad = [g for r in outcome.records for g in r.gates if not g.passed]
        logs = sorted({g.log for g in bad})
        parts.append(f"{len(bad)} gate check(s) failed on {', '.join(logs)}" if bad
                     else f"all {len(outcome.gate_names)} gate(s) passed")
    return "; ".join(parts) + f" in {outcome.duration_s:.1f} s"
