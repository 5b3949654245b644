"""trajectory.csv: one row per keyframe, the contract's columns that the solve produced.

``t`` is seconds (since the Unix epoch for ROS logs, since the file's own clock for CSV) with
nanosecond digits; it is written from the integer ``t_ns`` column when the trajectory has one,
so no precision is lost to float64 at epoch scale. Unknown values (no position in an
attitude-only run) are empty fields.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd

from roamcal.fsutil import atomic_write_text
from roamcal.solution import TRAJECTORY_COLUMNS


def format_seconds(t_ns: np.ndarray) -> np.ndarray:
    """Return int64 nanoseconds as exact decimal seconds strings ('1700000000.123456789')."""
    t = np.asarray(t_ns, dtype=np.int64)
    whole, frac = np.divmod(np.abs(t), 1_000_000_000)
    sign = np.where(t < 0, "-", "")
    return np.char.add(np.char.add(sign, whole.astype(str)),
                       np.char.add(".", np.char.zfill(frac.astype(str), 9)))


def trajectory_csv(trajectory: pd.DataFrame) -> str:
    """Return the trajectory as CSV text (columns in contract order, those present)."""
    cols = [c for c in TRAJECTORY_COLUMNS if c in trajectory.columns]
    if "t" not in cols:
        raise ValueError("a trajectory needs a 't' column")
    table = trajectory.loc[:, cols].copy()
    if "t_ns" in trajectory.columns:
        table["t"] = format_seconds(trajectory["t_ns"].to_numpy())
    else:
        table["t"] = [f"{v:.9f}" for v in trajectory["t"].to_numpy(dtype=float)]
    buf = io.StringIO()
    table.to_csv(buf, index=False, float_format="%.10g", na_rep="", lineterminator="\n")
    return buf.getvalue()


def write_trajectory(path: str | Path, trajectory: pd.DataFrame) -> Path:
    """Write trajectory.csv atomically; return its path."""
    atomic_write_text(path, trajectory_csv(trajectory))
    return Path(path)


def read_trajectory(path: str | Path) -> pd.DataFrame:
    """Read a trajectory.csv back (t as float seconds, plus exact ``t_ns``)."""
    table = pd.read_csv(path, dtype={"t": str})
    parts = table["t"].str.partition(".")
    whole, frac = parts[0], parts[2]
    neg = whole.str.startswith("-")
    ns = (whole.str.lstrip("-").astype(np.int64) * 1_000_000_000
          + frac.str.ljust(9, "0").str[:9].astype(np.int64))
    table["t_ns"] = np.where(neg, -ns, ns)
    table["t"] = table["t_ns"] * 1e-9
    return table
