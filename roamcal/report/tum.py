"""trajectory.tum: the trajectory in the TUM RGB-D format that evo reads (``evo_ape tum ...``).

One line per keyframe, space separated: ``timestamp tx ty tz qx qy qz qw`` — seconds (with
nanosecond digits), position in the local ENU world frame (metres), orientation of the base
frame as a Hamilton quaternion, scalar LAST (TUM's order, unlike trajectory.csv). Lines starting
with ``#`` are comments. Rows without an orientation are left out; an attitude-only run has no
position, so its positions are written as 0 and the header says so.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd

from roamcal.fsutil import atomic_write_text
from roamcal.report.trajectory import format_seconds

TUM_COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


def _seconds(trajectory: pd.DataFrame) -> np.ndarray:
    """Return exact decimal-second strings (from ``t_ns`` when present)."""
    if "t_ns" in trajectory.columns:
        return format_seconds(trajectory["t_ns"].to_numpy())
    t_ns = np.round(trajectory["t"].to_numpy(dtype=float) * 1e9).astype(np.int64)
    return format_seconds(t_ns)


def tum_text(trajectory: pd.DataFrame) -> str:
    """Return the trajectory as TUM text (header comment, then one pose a line)."""
    quat = trajectory.reindex(columns=["qx", "qy", "qz", "qw"]).to_numpy(dtype=float)
    pos = trajectory.reindex(columns=["x", "y", "z"]).to_numpy(dtype=float)
    keep = np.all(np.isfinite(quat), axis=1)
    no_position = not np.isfinite(pos[keep]).any()
    pos = np.where(np.isfinite(pos), pos, 0.0)
    stamps = _seconds(trajectory)[keep]
    buf = io.StringIO()
    buf.write("# " + " ".join(TUM_COLUMNS) + "  (ENU metres at the datum; quaternion xyzw)\n")
    if no_position:
        buf.write("# attitude-only run: position unknown, written as 0\n")
    body = np.column_stack([pos[keep], quat[keep]])
    for stamp, row in zip(stamps, body, strict=True):
        buf.write(stamp + " " + " ".join(f"{v:.9g}" for v in row) + "\n")
    return buf.getvalue()


def write_tum(path: str | Path, trajectory: pd.DataFrame) -> Path:
    """Write trajectory.tum atomically; return its path."""
    atomic_write_text(path, tum_text(trajectory))
    return Path(path)
