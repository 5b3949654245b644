"""plotdata.npz: the few series report.html plots that no other output file holds.

``roamcal report DIR`` rebuilds report.html from a run's files alone: trajectory.csv,
residuals.csv, residuals.json, calibration.yaml and this file. It holds, decimated to at most
:data:`MAX_POINTS` samples per series (times in float seconds, same clock as trajectory.csv):

- ``gnss/<sensor>/t``, ``/enu`` (n, 3) [m, local ENU at the datum], ``/lla`` (n, 3)
  [deg, deg, m] (when the datum is known), ``/downweighted`` (bool: the robust kernel
  down-weighted the fix, matched by timestamp with residuals.csv)
- ``mag/<sensor>/t``, ``/raw`` (n, 3) readings, ``/calibrated`` (n, 3) M⁻¹(z − s) with the
  estimated hard iron s and soft iron M, both in the reading's unit (``/unit``)
- ``odom/<sensor>/t``, ``/predicted`` (speed from the readings and the estimated gains),
  ``/estimated`` (forward speed of the solved trajectory at the same times) [m/s]
- ``bias/t``, ``bias/gyro`` (n, 3) [rad/s], ``bias/accel`` (n, 3) [m/s^2]

Arrays only (no pickles); read it with :func:`read_plotdata`.
"""

from __future__ import annotations

import io
import zipfile
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd

from roamcal import geometry as geo
from roamcal.config import Datum
from roamcal.fsutil import atomic_write_bytes
from roamcal.models import SENSORS
from roamcal.models.twist import TwistSensor
from roamcal.solution import Solution
from roamcal.stream import MeasurementStream, SensorKind

PLOTDATA_FILE = "plotdata.npz"
#: Samples kept per plotted series (an hour at 100 Hz would make a slow, heavy report).
MAX_POINTS = 4000

PlotData = dict[str, np.ndarray]


def stride_index(n: int, max_points: int = MAX_POINTS) -> np.ndarray:
    """Return indices that keep at most ``max_points`` of ``n`` evenly (the last one included)."""
    if n <= max_points:
        return np.arange(n)
    idx = np.linspace(0, n - 1, max_points).round().astype(np.int64)
    return np.unique(idx)


def _seconds(t_ns: np.ndarray) -> np.ndarray:
    return np.asarray(t_ns, dtype=np.int64) * 1e-9


def gnss_fixes(stream: MeasurementStream, solution: Solution, datum: Datum | None
               ) -> dict[str, pd.DataFrame]:
    """Return per GNSS sensor its fixes: t (s), e n u (m), lat lon alt (deg, m), downweighted."""

    out: dict[str, pd.DataFrame] = {}
    for name, data in stream.items():
        if data.kind != SensorKind.GNSS:
            continue
        table = data.table
        frame = pd.DataFrame({"t_ns": table["t_ns"].to_numpy(dtype=np.int64)})
        if {"lat", "lon", "alt"} <= set(table.columns):
            lla = table[["lat", "lon", "alt"]].to_numpy(dtype=float)
            frame["lat"], frame["lon"], frame["alt"] = lla.T
            if datum is not None:
                frame["e"], frame["n"], frame["u"] = geo.geodetic_to_enu(
                    lla[:, 0], lla[:, 1], lla[:, 2], (datum.lat, datum.lon, datum.alt)).T
        else:
            enu = table[["x", "y", "z"]].to_numpy(dtype=float)
            frame["e"], frame["n"], frame["u"] = enu.T
            if datum is not None:
                frame["lat"], frame["lon"], frame["alt"] = geo.enu_to_geodetic(
                    enu, (datum.lat, datum.lon, datum.alt))
        frame["downweighted"] = False
        res = solution.residuals.get(name)
        if res is not None and "downweighted" in res.table.columns:
            down = set(res.table.loc[res.table["downweighted"].to_numpy(dtype=bool), "t_ns"])
            frame["downweighted"] = frame["t_ns"].isin(down)
        frame.insert(0, "t", _seconds(frame["t_ns"].to_numpy()))
        out[name] = frame
    return out


def forward_speed(trajectory: pd.DataFrame) -> np.ndarray | None:
    """Return the base frame's forward velocity (m/s) per trajectory row, or None without one."""
    cols = ["qw", "qx", "qy", "qz", "vx", "vy", "vz"]
    if not set(cols) <= set(trajectory.columns):
        return None
    w, x, y, z, vx, vy, vz = trajectory[cols].to_numpy(dtype=float).T
    # first column of R_WB: the body x axis in the world
    ax = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    return ax[0] * vx + ax[1] * vy + ax[2] * vz


def _value(solution: Solution, sensor: str, name: str, default: object) -> np.ndarray:
    try:
        return np.asarray(solution.param(sensor, name).value, dtype=float)
    except KeyError:
        return np.asarray(default, dtype=float)


def _param(solution: Solution, sensor: str, name: str) -> float:
    """Return a scalar parameter's estimate (1.0 when the solution lacks it)."""
    return float(_value(solution, sensor, name, 1.0))


def _add_odometry(out: PlotData, stream: MeasurementStream, solution: Solution) -> None:
    fwd = forward_speed(solution.trajectory)
    if fwd is None or not np.isfinite(fwd).any():
        return
    t_traj = solution.trajectory["t"].to_numpy(dtype=float)
    for name, data in stream.items():
        kind = SENSORS.get(data.kind)
        if kind is None or not issubclass(kind, TwistSensor):
            continue
        pred = kind.predicted_speed(data.table, partial(_param, solution, name))
        idx = stride_index(len(pred))
        t = _seconds(data.table["t_ns"].to_numpy())[idx]
        out[f"odom/{name}/t"] = t
        out[f"odom/{name}/predicted"] = pred[idx]
        out[f"odom/{name}/estimated"] = np.interp(t, t_traj, fwd, left=np.nan, right=np.nan)


def _add_magnetometers(out: PlotData, stream: MeasurementStream, solution: Solution) -> None:
    for name, data in stream.items():
        if data.kind != SensorKind.MAGNETOMETER:
            continue
        idx = stride_index(len(data))
        raw = data.table[["mag_x", "mag_y", "mag_z"]].to_numpy(dtype=float)[idx]
        s = _value(solution, name, "hard_iron", np.zeros(3))
        m = _value(solution, name, "soft_iron", np.eye(3)).reshape(3, 3)
        try:
            cal = np.linalg.solve(m, (raw - s).T).T
        except np.linalg.LinAlgError:
            cal = np.full_like(raw, np.nan)
        out[f"mag/{name}/t"] = _seconds(data.table["t_ns"].to_numpy())[idx]
        out[f"mag/{name}/raw"] = raw
        out[f"mag/{name}/calibrated"] = cal
        out[f"mag/{name}/unit"] = np.array(data.units.get("mag", ""))


def plot_data(solution: Solution, stream: MeasurementStream | None) -> PlotData:
    """Return the series report.html needs beyond the other output files."""
    out: PlotData = {}
    if stream is not None:
        for name, fixes in gnss_fixes(stream, solution, solution.datum).items():
            idx = stride_index(len(fixes))
            f = fixes.iloc[idx]
            out[f"gnss/{name}/t"] = f["t"].to_numpy(dtype=float)
            if {"e", "n", "u"} <= set(f.columns):
                out[f"gnss/{name}/enu"] = f[["e", "n", "u"]].to_numpy(dtype=float)
            if {"lat", "lon", "alt"} <= set(f.columns):
                out[f"gnss/{name}/lla"] = f[["lat", "lon", "alt"]].to_numpy(dtype=float)
            out[f"gnss/{name}/downweighted"] = f["downweighted"].to_numpy(dtype=bool)
        _add_magnetometers(out, stream, solution)
        _add_odometry(out, stream, solution)
    bias = solution.bias_series
    if bias is not None and len(bias):
        idx = stride_index(len(bias))
        b = bias.iloc[idx]
        out["bias/t"] = b["t"].to_numpy(dtype=float)
        for group in ("gyro", "accel"):
            cols = [f"{group}_bias_{a}" for a in "xyz"]
            if set(cols) <= set(b.columns):
                out[f"bias/{group}"] = b[cols].to_numpy(dtype=float)
    return out


def write_plotdata(path: str | Path, data: PlotData) -> Path:
    """Write plotdata.npz atomically (compressed); return its path."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **data)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def read_plotdata(path: str | Path) -> PlotData:
    """Read plotdata.npz (empty when absent or unreadable: the report then shows less)."""
    p = Path(path)
    if not p.exists():
        return {}
    try:
        with np.load(p, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile):
        return {}


def sensors_of(data: PlotData, group: str) -> list[str]:
    """Return the sensor names that have series in ``group`` (gnss, mag, odom)."""
    names = []
    for key in data:
        parts = key.split("/")
        if len(parts) == 3 and parts[0] == group and parts[1] not in names:
            names.append(parts[1])
    return names
