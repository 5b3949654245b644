"""residuals.csv: every measurement's residual, one row per reading and component.

Columns: ``t`` (seconds, nanosecond digits, the log's clock), ``sensor``, ``component``,
``residual`` (prediction − reading, in ``unit``), ``whitened`` (residual / sigma: ~N(0, 1)
when the noise setting fits), ``downweighted`` (the robust kernel reduced its weight),
``unit``, ``outlier`` (rejected before the solve; not in residuals.json's statistics).
Rows come sensor by sensor, each in time order. residuals.json summarises the same numbers.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd

from roamcal.fsutil import atomic_write_text
from roamcal.report.trajectory import format_seconds
from roamcal.solution import SensorResiduals, Solution

RESIDUALS_CSV_FILE = "residuals.csv"
RESIDUALS_CSV_COLUMNS = ("t", "sensor", "component", "residual", "whitened", "downweighted",
                         "unit", "outlier")


def _flags(table: pd.DataFrame, column: str) -> np.ndarray:
    if column in table.columns:
        return table[column].to_numpy(dtype=bool)
    return np.zeros(len(table), dtype=bool)


def long_table(res: SensorResiduals) -> pd.DataFrame:
    """Return one sensor's residuals as rows of (t, sensor, component, ...)."""
    table = res.table
    n = len(table)
    stamps = format_seconds(table["t_ns"].to_numpy())
    down, out = _flags(table, "downweighted"), _flags(table, "outlier")
    parts = []
    for comp, unit in zip(res.components, res.units, strict=True):
        wcol = f"w_{comp}"
        white = (table[wcol].to_numpy(dtype=float) if wcol in table.columns
                 else np.full(n, np.nan))
        parts.append(pd.DataFrame({
            "t": stamps, "sensor": res.sensor, "component": comp,
            "residual": table[comp].to_numpy(dtype=float), "whitened": white,
            "downweighted": down, "unit": unit, "outlier": out}))
    if not parts:
        return pd.DataFrame(columns=list(RESIDUALS_CSV_COLUMNS))
    frame = pd.concat(parts, ignore_index=True)
    order = np.argsort(np.tile(np.arange(n), len(parts)), kind="stable")
    return frame.iloc[order]


def residuals_csv(solution: Solution) -> str:
    """Return residuals.csv text."""
    frames = [long_table(r) for r in solution.residuals.values()]
    frame = (pd.concat(frames, ignore_index=True) if frames
             else pd.DataFrame(columns=list(RESIDUALS_CSV_COLUMNS)))
    buf = io.StringIO()
    frame.loc[:, list(RESIDUALS_CSV_COLUMNS)].to_csv(
        buf, index=False, float_format="%.8g", na_rep="", lineterminator="\n")
    return buf.getvalue()


def write_residuals_csv(path: str | Path, solution: Solution) -> Path:
    """Write residuals.csv atomically; return its path."""
    atomic_write_text(path, residuals_csv(solution))
    return Path(path)


def read_residuals_csv(path: str | Path) -> pd.DataFrame:
    """Read residuals.csv back (t as float seconds; flags as bool)."""
    table = pd.read_csv(path, dtype={"sensor": str, "component": str, "unit": str},
                        keep_default_na=False, na_values={"residual": [""], "whitened": [""]})
    for col in ("t", "residual", "whitened"):
        table[col] = pd.to_numeric(table[col], errors="coerce")
    for col in ("downweighted", "outlier"):
        if col in table.columns:
            table[col] = table[col].astype(str).str.lower().eq("true")
    return table
