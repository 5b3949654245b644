"""Batch summary: ``summary.json`` (everything) and ``summary.csv`` (one row per log).

Values come from each log's output files (calibration.yaml, residuals.json). Column names of the
CSV are the gate spellings (``wheels.k_speed``, ``wheels.k_speed.sigma``, ``imu.gyro_bias[2]``,
``gnss.whitened_rms``), so a number seen in the summary can be gated on as it is written.
"""

from __future__ import annotations

import csv
import io
import json
import math
import socket
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from roamcal import __version__
from roamcal.batch.gates import residual_sensors
from roamcal.batch.outcome import BatchOutcome, LogRecord
from roamcal.batch.plan import LogJob
from roamcal.fsutil import atomic_write_text

SUMMARY_FILE = "summary.json"
SUMMARY_CSV_FILE = "summary.csv"

#: Residual statistics carried into the summary (per sensor).
SUMMARY_STATS = ("count", "rms", "whitened_rms", "downweighted")
FIXED_COLUMNS = ("log", "stem", "status", "exit_code", "duration_s", "messages", "gates_failed",
                 "error")


def _num(value: Any) -> float | int | None:
    """Return a JSON-safe number (None for missing or non-finite)."""
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, int):
        return value
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _nested(value: Any) -> Any:
    """Return a scalar, vector or matrix as JSON-safe nested lists."""
    if isinstance(value, list | tuple):
        return [_nested(v) for v in value]
    return _num(value)


def status(record: LogRecord) -> str:
    """Return ``ok``, ``gate_failed``, ``failed`` or ``timed_out`` (stopped by the timeout)."""
    if not record.result.ok:
        return "timed_out" if record.result.timed_out else "failed"
    return "gate_failed" if record.gates_failed else "ok"


def exit_code(record: LogRecord) -> int:
    """Return the log's own exit status (0 ok, 1 a gate failed, 2 the run failed or stopped)."""
    return {"ok": 0, "gate_failed": 1, "failed": 2, "timed_out": 2}[status(record)]


def key_params(outputs: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Return every estimated parameter (one with a sigma) as ``sensor.param`` → value/sigma."""
    out: dict[str, dict[str, Any]] = {}
    sensors = (outputs.get("calibration") or {}).get("sensors") or {}
    for sensor, params in sensors.items():
        if not isinstance(params, dict):
            continue
        for name, entry in params.items():
            if isinstance(entry, dict) and entry.get("sigma") is not None:
                out[f"{sensor}.{name}"] = {"value": _nested(entry.get("value")),
                                           "sigma": _nested(entry.get("sigma")),
                                           "unit": entry.get("unit", "")}
    return out


def residual_stats(outputs: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Return per sensor the summary's residual statistics (those the file has)."""
    out: dict[str, dict[str, Any]] = {}
    for sensor, stats in residual_sensors(outputs.get("residuals") or {}).items():
        picked = {k: _num(stats[k]) for k in SUMMARY_STATS if k in stats}
        if picked:
            out[sensor] = picked
    return out


def log_entry(record: LogRecord) -> dict[str, Any]:
    """Return one log's summary.json entry."""
    r = record.result
    return {
        "log": r.log, "stem": r.stem, "status": status(record), "exit_code": exit_code(record),
        "duration_s": round(r.duration_s, 3), "messages": r.messages, "host": r.host,
        "error": r.error or None, "error_type": r.error_type or None,
        "detail": r.detail or None,
        "params": key_params(record.outputs), "residuals": residual_stats(record.outputs),
        "gates": [{"gate": g.gate, "passed": g.passed, "value": _num(g.value),
                   "message": g.message} for g in record.gates],
        "checks": [{**c, "value": _num(c.get("value")), "accepted": record.accepted}
                   for c in record.checks],
    }


def pending_entry(job: LogJob) -> dict[str, Any]:
    """Return the summary.json entry of a log that has not finished (yet)."""
    return {"log": job.log, "stem": job.stem, "status": "pending", "exit_code": None,
            "duration_s": None, "messages": None, "host": None, "error": None,
            "error_type": None, "detail": None, "params": {}, "residuals": {}, "gates": [],
            "checks": []}


def metadata() -> Mapping[str, Any]:
    """Return who made a batch: roamcal version and host."""
    return {"roamcal": __version__, "host": socket.gethostname()}


def summary_doc(outcome: BatchOutcome) -> dict[str, Any]:
    """Return the whole summary.json document.

    Written after every finished log: until the batch ends ``complete`` is false, the logs
    still to run are listed as ``pending`` and ``exit_code`` is null.
    """
    entries = [log_entry(r) for r in outcome.records] + [pending_entry(j)
                                                         for j in outcome.pending]
    counts = Counter(e["status"] for e in entries)
    return {
        **metadata(),
        "started": outcome.started.isoformat(timespec="seconds"),
        "duration_s": round(outcome.duration_s, 3),
        "mode": outcome.mode,
        "jobs": outcome.jobs,
        "scheduler": outcome.scheduler,
        "exit_code": outcome.exit_code if outcome.complete else None,
        "complete": outcome.complete,
        "timeout_per_log_s": outcome.timeout_s,
        "counts": {"logs": len(entries), "ok": counts.get("ok", 0),
                   "gate_failed": counts.get("gate_failed", 0),
                   "failed": counts.get("failed", 0),
                   "timed_out": counts.get("timed_out", 0),
                   "pending": counts.get("pending", 0)},
        "gates": list(outcome.gate_names),
        "logs": entries,
    }


def _flatten(prefix: str, value: Any, suffix: str = "") -> dict[str, Any]:
    """Return ``{prefix[i][j]suffix: x}`` for a vector or matrix, ``{prefix+suffix: x}`` else."""
    arr = np.asarray(value if value is not None else np.nan, dtype=object)
    if arr.ndim == 0:
        return {prefix + suffix: _num(value)}
    return {prefix + "".join(f"[{i}]" for i in idx) + suffix: _num(arr[idx])
            for idx in np.ndindex(arr.shape)}


def csv_row(entry: dict[str, Any]) -> dict[str, Any]:
    """Return one log's summary.csv row (gate spellings as column names)."""
    row = {k: entry.get(k) for k in FIXED_COLUMNS}
    row["gates_failed"] = sum(not g["passed"] for g in entry["gates"]) + sum(
        not c["accepted"] for c in entry.get("checks") or [])
    for key, p in entry["params"].items():
        row.update(_flatten(key, p["value"]))
        row.update(_flatten(key, p["sigma"], ".sigma"))
    for sensor, stats in entry["residuals"].items():
        for stat, value in stats.items():
            row[f"{sensor}.{stat}"] = value
    return row


#: First characters that make a spreadsheet read a cell as a formula (OWASP's list).
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def _cell(value: Any) -> str:
    """Format a CSV cell (floats with 10 significant digits, missing as empty).

    A text cell that a spreadsheet would run as a formula (a log called ``=HYPERLINK(...)``)
    gets a leading apostrophe; numbers are written as they are.
    """
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.10g}"
    if isinstance(value, bool | int):
        return str(value)
    text = str(value)
    return "'" + text if text.startswith(FORMULA_START) else text


def summary_csv(entries: list[dict[str, Any]]) -> str:
    """Return summary.csv: fixed columns, then every parameter and statistic seen, in order."""
    rows = [csv_row(e) for e in entries]
    columns = list(FIXED_COLUMNS)
    for row in rows:
        columns += [k for k in row if k not in columns]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    return buf.getvalue()


def write_summary(out_dir: Path, outcome: BatchOutcome) -> tuple[Path, Path]:
    """Write DIR/summary.csv, then DIR/summary.json (it marks a finished batch), atomically."""
    doc = summary_doc(outcome)
    js, cs = out_dir / SUMMARY_FILE, out_dir / SUMMARY_CSV_FILE
    atomic_write_text(cs, summary_csv(doc["logs"]))
    atomic_write_text(js, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return js, cs
