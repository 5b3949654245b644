"""calibration.yaml: the calibration a run produced, as a document and as a file.

Schema (a public contract)::

    checks:                # the built-in quality checks (roamcal.checks), first
      status: passed | failed | accepted     # accepted: failed, --accept-checks given
      accepted: false
      failed: [{check, sensor, parameter, value, limit, message}]
      checked: {converged: [solver], downweighted: [<sensor>...], physical_range: [...]}
    roamcal_version: 0.1.0
    created: 2026-01-01T00:00:00Z
    log: {files: [{name, path, bytes, sha256}], start_s, end_s, duration_s, sensors: {...}}
    config: {path, sha256}
    datum: {lat, lon, alt} | null
    solver: {method, iterations, initial_error, final_error, seconds, converged, ...}
    sensors:
      <name>:
        kind: imu
        <param>: {value, sigma, unit, estimated, fixed, prior_sigma, observable, note}
    notes: [...]
    correlations: [{a, b, rho}]
    extras: {...}          # pipeline-specific numbers, e.g. the field-norm spread

``value`` and ``sigma`` have the parameter's shape (numbers, lists, nested rows for matrices);
``sigma`` is null for a fixed parameter. Reading the file back into a config
(``--calibration``, chaining runs) is :mod:`roamcal.config.calibration_file`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from roamcal import __version__
from roamcal.config import Config
from roamcal.fsutil import atomic_write_text, content_digest
from roamcal.solution import ParamEstimate, Solution
from roamcal.stream import MeasurementStream


def plain(value: Any) -> Any:
    """Return numpy values as plain floats / nested lists (NaN and inf as None) for YAML/JSON."""
    if value is None:
        return None
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple) and not isinstance(value, np.ndarray):
        return [plain(v) for v in value]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, str):
        return value
    arr = np.asarray(value)
    if arr.dtype.kind in "fiu":
        if arr.ndim == 0:
            x = float(arr)
            return x if math.isfinite(x) else None
        return [plain(v) for v in arr]
    return str(value)


def file_identity(path: str | Path) -> dict[str, Any]:
    """Return name, path, size and SHA-256 of a log (a ROS 2 bag folder: over its files)."""
    p = Path(path)
    size, sha = content_digest(p)
    return {"name": p.name, "path": str(p.resolve()), "bytes": size, "sha256": sha}


def param_entry(p: ParamEstimate) -> dict[str, Any]:
    """Return one parameter's calibration.yaml entry."""
    entry: dict[str, Any] = {
        "value": plain(p.value), "sigma": plain(p.sigma), "unit": p.unit,
        "estimated": bool(p.estimated), "fixed": not p.estimated,
    }
    if p.prior_sigma is not None:
        entry["prior_sigma"] = plain(p.prior_sigma)
    entry["observable"] = plain(p.observable)
    if p.note:
        entry["note"] = p.note
    return entry


def _log_section(logs: Sequence[str | Path], stream: MeasurementStream | None) -> dict[str, Any]:
    out: dict[str, Any] = {"files": [file_identity(x) for x in logs if Path(x).exists()]}
    if stream is not None and len(stream):
        t0, t1 = stream.t0_ns, stream.t1_ns
        out.update(start_s=t0 * 1e-9, end_s=t1 * 1e-9, duration_s=(t1 - t0) * 1e-9)
        out["sensors"] = {
            name: {"kind": d.kind.value, "source": str(d.source), "samples": len(d),
                   "rate_hz": round(d.rate_hz, 3), "units": dict(d.units),
                   "dropped": {k: v for k, v in d.drops.as_dict().items() if v and k != "read"}}
            for name, d in stream.items()}
    return out


def solver_entry(solution: Solution) -> dict[str, Any]:
    """Return how the solve went, as calibration.yaml's ``solver`` section holds it."""
    s = solution.solver
    return {"method": s.method, "iterations": int(s.iterations),
            "initial_error": plain(s.initial_error), "final_error": plain(s.final_error),
            "seconds": round(float(s.seconds), 3), "converged": bool(s.converged),
            "keyframes": int(s.n_keyframes), "factors": int(s.n_factors)}


def correlation_entries(solution: Solution) -> list[dict[str, Any]]:
    """Return the strongly correlated pairs, as calibration.yaml's ``correlations`` holds them."""
    return [{"a": a, "b": b, "rho": round(float(r), 4)} for a, b, r in solution.correlations]


def calibration_doc(solution: Solution, *, config: Config | None = None,
                    logs: Sequence[str | Path] = (),
                    stream: MeasurementStream | None = None) -> dict[str, Any]:
    """Return the calibration.yaml document of a solution."""
    sensors: dict[str, dict[str, Any]] = {}
    for p in solution.params:
        entry = sensors.setdefault(p.sensor, {})
        if "kind" not in entry:
            kind = None
            if config is not None and p.sensor in config.sensors:
                kind = config.sensors[p.sensor].kind.value
            elif stream is not None and p.sensor in stream:
                kind = stream[p.sensor].kind.value
            if kind:
                entry["kind"] = kind
        entry[p.name] = param_entry(p)
    doc: dict[str, Any] = {}
    if solution.checks is not None:
        doc["checks"] = solution.checks.as_doc()
    doc |= {
        "roamcal_version": __version__,
        "created": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "log": _log_section(logs, stream),
        "config": ({"path": config.path, "sha256": config.sha256 or None}
                   if config is not None else None),
        "datum": (None if solution.datum is None else
                  {"lat": solution.datum.lat, "lon": solution.datum.lon,
                   "alt": solution.datum.alt}),
        "solver": solver_entry(solution),
        "sensors": sensors,
        "notes": list(solution.notes),
        "correlations": correlation_entries(solution),
        "extras": plain(solution.extras),
    }
    return doc


def check_lines(checks: Any) -> list[str]:
    """Return the terminal lines of a run's failed built-in checks (none when all passed).

    ``checks`` is a :class:`roamcal.checks.CheckReport` (or None).
    """
    if checks is None or not checks.failed:
        return []
    word = "accepted (--accept-checks), as warnings" if checks.accepted else "FAILED"
    return [f"built-in quality checks {word}:",
            *(f"  {f.name}: {f.message}" for f in checks.failed)]


def calibration_yaml(solution: Solution, **kwargs: Any) -> str:
    """Return calibration.yaml text."""
    return yaml.safe_dump(calibration_doc(solution, **kwargs), sort_keys=False,
                          allow_unicode=True, width=100)


def write_calibration(path: str | Path, solution: Solution, **kwargs: Any) -> Path:
    """Write calibration.yaml atomically; return its path."""
    atomic_write_text(path, calibration_yaml(solution, **kwargs))
    return Path(path)


def _fmt(value: Any, sigma: Any) -> str:
    """Return 'v ± s', one element per line; matrix rows on one line each, sigmas below."""
    v = np.asarray(value, dtype=float)
    s = None if sigma is None else np.asarray(sigma, dtype=float)
    if v.ndim == 0:
        return f"{v:.6g}" + ("" if s is None else f" ± {s:.2g}")
    if v.ndim == 2:
        rows = []
        for i, row in enumerate(v):
            rows.append("[" + " ".join(f"{x:.4f}" for x in row) + "]")
            if s is not None:
                rows.append("±" + " ".join(f"{e:.1g}" for e in s[i]))
        return "\n".join(rows)
    return "\n".join(f"{x:.6g}" + ("" if s is None else f" ± {e:.2g}")
                     for x, e in zip(v, s if s is not None else [None] * len(v), strict=True))


def terminal_table(solution: Solution) -> Any:
    """Build a rich table of the calibration: value ± sigma, unit, estimated/fixed, notes."""
    from rich.markup import escape
    from rich.table import Table

    table = Table(title="calibration", title_justify="left", pad_edge=False)
    for col in ("parameter", "value ± sigma", "unit", "", "note"):
        table.add_column(col, overflow="fold")
    for p in solution.params:
        if not p.estimated:
            state = "fixed"
        elif p.observable is False:
            state = "[yellow]weak[/]"
        else:
            state = "est."
        table.add_row(escape(p.key), _fmt(p.value, p.sigma), escape(p.unit), state,
                      escape(p.note))
    return table
