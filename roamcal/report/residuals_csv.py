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
import pyarrow as pa
import pyarrow.csv as pacsv

from roamcal.fsutil import atomic_write_bytes
from roamcal.report.trajectory import format_seconds
from roamcal.solution import SensorResiduals, Solution

RESIDUALS_CSV_FILE = "residuals.csv"
RESIDUALS_CSV_COLUMNS = ("t", "sensor", "component", "residual", "whitened", "downweighted",
                         "unit", "outlier")
_SCHEMA = pa.schema([("t", pa.string()), ("sensor", pa.string()), ("component", pa.string()),
                     ("residual", pa.float32()), ("whitened", pa.float32()),
                     ("downweighted", pa.bool_()), ("unit", pa.string()),
                     ("outlier", pa.bool_())])


def _flags(table: pd.DataFrame, column: str) -> np.ndarray:
    if column in table.columns:
        return table[column].to_numpy(dtype=bool)
    return np.zeros(len(table), dtype=bool)


def long_table(res: SensorResiduals) -> pa.Table:
    """Return one sensor's residuals as rows of (t, sensor, component, ...), time-major."""
    table = res.table
    n, m = len(table), len(res.components)
    if n == 0 or m == 0:
        return _empty()
    stamps = format_seconds(table["t_ns"].to_numpy())
    residual = np.column_stack([table[c].to_numpy(dtype=float) for c in res.components])
    white = np.column_stack([
        table[f"w_{c}"].to_numpy(dtype=float) if f"w_{c}" in table.columns
        else np.full(n, np.nan) for c in res.components])
    # Residuals keep float32 precision (7 digits): ample for a residual, and half the file.
    return pa.table({
        "t": np.repeat(stamps, m),
        "sensor": pa.array([res.sensor] * (n * m)).dictionary_encode(),
        "component": pa.DictionaryArray.from_arrays(
            np.tile(np.arange(m, dtype=np.int32), n), list(res.components)),
        "residual": pa.array(residual.ravel().astype(np.float32), from_pandas=True),
        "whitened": pa.array(white.ravel().astype(np.float32), from_pandas=True),
        "downweighted": np.repeat(_flags(table, "downweighted"), m),
        "unit": pa.DictionaryArray.from_arrays(
            np.tile(np.arange(m, dtype=np.int32), n), list(res.units)),
        "outlier": np.repeat(_flags(table, "outlier"), m),
    })


def _empty() -> pa.Table:
    """Return a residual table with the columns and no rows."""
    return pa.table({c: pa.array([], type=pa.string()) for c in RESIDUALS_CSV_COLUMNS})


def residuals_csv_bytes(solution: Solution) -> bytes:
    """Return residuals.csv as bytes (pyarrow's C++ writer: ~10x pandas' to_csv here)."""
    buf = io.BytesIO()
    header = (",".join(RESIDUALS_CSV_COLUMNS) + "\n").encode()
    buf.write(header)
    options = pacsv.WriteOptions(include_header=False, quoting_style="none")
    for res in solution.residuals.values():
        part = long_table(res)
        if part.num_rows:
            pacsv.write_csv(part.cast(_SCHEMA), buf, options)
    return buf.getvalue()


def residuals_csv(solution: Solution) -> str:
    """Return residuals.csv text."""
    return residuals_csv_bytes(solution).decode()


def write_residuals_csv(path: str | Path, solution: Solution) -> Path:
    """Write residuals.csv atomically; return its path."""
    atomic_write_bytes(path, residuals_csv_bytes(solution))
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
