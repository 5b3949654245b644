"""The figures of report.html, each rendered to PNG bytes with matplotlib's Agg canvas.

Figures are built with :class:`matplotlib.figure.Figure` and
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg` directly, never pyplot: no global
backend switch, no figure registry, safe in worker processes; matplotlib itself is imported on
the first plot, not when this module is imported. Inputs are what a run's folder holds
(trajectory.csv, residuals.csv, plotdata.npz), so ``roamcal report DIR`` draws the same figures
as the run did. Times are plotted in seconds from the first trajectory time.
"""

from __future__ import annotations

import io
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from roamcal.report.plotdata import PlotData, sensors_of, stride_index

if TYPE_CHECKING:
    from matplotlib.figure import Figure

DPI = 80
COLORS = ("#1f77b4", "#2ca02c", "#d62728", "#9467bd", "#ff7f0e", "#8c564b")
MAX_RESIDUAL_POINTS = 3000


def new_figure(width: float, height: float) -> Figure:
    """Return a Figure bound to an Agg canvas (no pyplot, no global backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI)
    # fixed margins: a layout engine (constrained/tight) doubles the rendering time
    fig.subplots_adjust(left=0.75 / width, right=1 - 0.15 / width, bottom=0.5 / height,
                        top=1 - 0.3 / height, wspace=0.25, hspace=0.35)
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig: Figure) -> bytes:
    """Render a figure to PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def _t_ref(trajectory: pd.DataFrame) -> float:
    t = trajectory["t"].to_numpy(dtype=float) if "t" in trajectory.columns else np.zeros(0)
    return float(t[0]) if len(t) else 0.0


def _has_position(trajectory: pd.DataFrame) -> bool:
    return ({"x", "y"} <= set(trajectory.columns)
            and bool(np.isfinite(trajectory["x"].to_numpy(dtype=float)).any()))


def top_view(trajectory: pd.DataFrame, data: PlotData) -> bytes | None:
    """Plot the trajectory from above with GNSS fixes; down-weighted fixes as red crosses."""
    if not _has_position(trajectory):
        return None
    fig = new_figure(6.4, 5.4)
    ax = fig.add_subplot()
    idx = stride_index(len(trajectory))
    ax.plot(trajectory["x"].to_numpy(float)[idx], trajectory["y"].to_numpy(float)[idx],
            color=COLORS[0], lw=1.5, label="estimated trajectory", zorder=3)
    for i, name in enumerate(sensors_of(data, "gnss")):
        enu = data.get(f"gnss/{name}/enu")
        if enu is None:
            continue
        down = data.get(f"gnss/{name}/downweighted", np.zeros(len(enu), dtype=bool))
        ax.scatter(enu[~down, 0], enu[~down, 1], s=6, color=COLORS[(i + 1) % len(COLORS)],
                   alpha=0.6, label=f"{name} fixes", zorder=2, rasterized=True)
        if down.any():
            ax.scatter(enu[down, 0], enu[down, 1], s=40, marker="x", color=COLORS[2],
                       label=f"{name} down-weighted ({int(down.sum())})", zorder=4)
    ax.plot(trajectory["x"].iloc[0], trajectory["y"].iloc[0], "o", color="k", ms=5,
            label="start", zorder=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title("trajectory, top view (ENU at the datum)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return png_bytes(fig)


def altitude_speed(trajectory: pd.DataFrame, data: PlotData) -> bytes | None:
    """Plot altitude (trajectory and GNSS) and speed over time."""
    if not _has_position(trajectory):
        return None
    t0 = _t_ref(trajectory)
    idx = stride_index(len(trajectory))
    tr = trajectory.iloc[idx]
    t = tr["t"].to_numpy(float) - t0
    fig = new_figure(8.0, 4.6)
    ax1, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"hspace": 0.12})
    ax1.plot(t, tr["z"].to_numpy(float), color=COLORS[0], label="estimated")
    for i, name in enumerate(sensors_of(data, "gnss")):
        enu = data.get(f"gnss/{name}/enu")
        if enu is not None:
            ax1.scatter(data[f"gnss/{name}/t"] - t0, enu[:, 2], s=4, alpha=0.5,
                        color=COLORS[(i + 1) % len(COLORS)], label=f"{name} fixes",
                        rasterized=True)
    ax1.set_ylabel("up [m]")
    ax1.set_title("altitude and speed")
    ax1.legend(fontsize=8, loc="best")
    ax1.grid(alpha=0.3)
    if {"vx", "vy", "vz"} <= set(tr.columns):
        v = tr[["vx", "vy", "vz"]].to_numpy(float)
        ax2.plot(t, np.linalg.norm(v, axis=1), color=COLORS[0], label="|v|")
        ax2.plot(t, np.linalg.norm(v[:, :2], axis=1), color=COLORS[1], lw=0.8, ls="--",
                 label="horizontal")
        ax2.legend(fontsize=8, loc="best")
    ax2.set_ylabel("speed [m/s]")
    ax2.set_xlabel("time [s]")
    ax2.grid(alpha=0.3)
    return png_bytes(fig)


def residual_figure(table: pd.DataFrame, sensor: str, t0: float) -> bytes | None:
    """Plot one sensor's whitened residuals: histogram per component and over time."""
    rows = table.loc[table["sensor"] == sensor]
    if rows.empty:
        return None
    rejected = (rows.loc[rows["outlier"].to_numpy(bool)] if "outlier" in rows.columns
                else rows.iloc[:0])
    if len(rejected) < len(rows):
        rows = rows.loc[~rows.index.isin(rejected.index)]
    fig = new_figure(9.0, 3.2)
    ax_h, ax_t = fig.subplots(1, 2, width_ratios=(1, 2))
    white = rows["whitened"].to_numpy(float)
    use_white = bool(np.isfinite(white).any())
    col = "whitened" if use_white else "residual"
    vals = rows[col].to_numpy(float)
    finite = vals[np.isfinite(vals)]
    lim = float(np.percentile(np.abs(finite), 99.5)) * 1.1 if len(finite) else 1.0
    lim = max(lim, 3.5) if use_white else (lim or 1.0)
    bins = np.linspace(-lim, lim, 41)
    n_comp = rows["component"].nunique()
    for i, (comp, part) in enumerate(rows.groupby("component", sort=False)):
        c = COLORS[i % len(COLORS)]
        v = part[col].to_numpy(float)
        ok = np.isfinite(v)
        if ok.any():  # a held component (planar z, roll, pitch) has no whitened residual
            ax_h.hist(np.clip(v[ok], -lim, lim), bins=bins, density=True, histtype="step",
                      color=c, label=str(comp))
        idx = stride_index(len(part), MAX_RESIDUAL_POINTS)
        tt = part["t"].to_numpy(float)[idx] - t0
        ax_t.plot(tt, v[idx], ".", ms=2, color=c, alpha=0.6, rasterized=True)
        down = part["downweighted"].to_numpy(bool)[idx] if "downweighted" in part else None
        if down is not None and down.any():
            ax_t.plot(tt[down], v[idx][down], "x", ms=6, color="#d62728")
    if len(rejected) and len(rejected) < len(table.loc[table["sensor"] == sensor]):
        idx = stride_index(len(rejected), MAX_RESIDUAL_POINTS)
        rv = np.clip(rejected[col].to_numpy(float)[idx], -lim, lim)
        ax_t.plot(rejected["t"].to_numpy(float)[idx] - t0, rv, ".", ms=2, color="#999999",
                  alpha=0.5, rasterized=True,
                  label=f"rejected before the solve ({len(rejected) // max(1, n_comp)})")
        ax_t.legend(fontsize=7, loc="upper right")
    if use_white:
        x = np.linspace(-lim, lim, 200)
        ax_h.plot(x, np.exp(-0.5 * x * x) / np.sqrt(2 * np.pi), "k--", lw=0.8, label="N(0,1)")
        for s in (-3, 3):
            ax_t.axhline(s, color="k", lw=0.5, ls=":")
    unit = "" if use_white else f" [{rows['unit'].iloc[0]}]"
    ax_h.set_xlabel(("whitened residual" if use_white else "residual") + unit)
    ax_h.legend(fontsize=7, loc="upper right")
    ax_h.set_title(f"{sensor}: residuals")
    ax_t.set_xlabel("time [s]")
    ax_t.set_ylim(-lim, lim)
    ax_t.set_title("over time (red x: down-weighted)")
    ax_t.grid(alpha=0.3)
    return png_bytes(fig)


def bias_figure(data: PlotData, t0: float) -> bytes | None:
    """Plot the IMU gyro and accelerometer bias over time."""
    if "bias/t" not in data:
        return None
    t = data["bias/t"] - t0
    groups = [(g, u) for g, u in (("gyro", "rad/s"), ("accel", "m/s²")) if f"bias/{g}" in data]
    if not groups:
        return None
    fig = new_figure(8.0, 2.3 * len(groups) + 0.4)
    axes = np.atleast_1d(fig.subplots(len(groups), 1, sharex=True, squeeze=False)[:, 0])
    fig.subplots_adjust(hspace=0.12)
    for ax, (group, unit) in zip(axes, groups, strict=True):
        series = data[f"bias/{group}"]
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
        for j, axis in enumerate("xyz"):
            ax.plot(t, series[:, j], color=COLORS[j], label=axis)
        ax.set_ylabel(f"{group} bias [{unit}]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best", ncols=3)
    axes[0].set_title("IMU bias over time")
    axes[-1].set_xlabel("time [s]")
    return png_bytes(fig)


def magnetometer_figure(data: PlotData, sensor: str, t0: float) -> bytes | None:
    """Plot a magnetometer's field norm over time and its x-y projection, raw and calibrated."""
    raw = data.get(f"mag/{sensor}/raw")
    cal = data.get(f"mag/{sensor}/calibrated")
    if raw is None or cal is None:
        return None
    unit = str(data.get(f"mag/{sensor}/unit", np.array("")))
    t = data[f"mag/{sensor}/t"] - t0
    fig = new_figure(9.0, 3.6)
    ax_n, ax_p = fig.subplots(1, 2, width_ratios=(2, 1))
    for arr, label, c in ((raw, "raw", COLORS[2]), (cal, "calibrated", COLORS[0])):
        norm = np.linalg.norm(arr, axis=1)
        med = np.nanmedian(norm)
        if not np.isfinite(med) or med == 0:
            continue
        spread = np.nanstd(norm) / med
        ax_n.plot(t, 100 * (norm / med - 1), lw=0.8, color=c,
                  label=f"{label} (std {spread:.2%})")
        ax_p.plot(arr[:, 0] / med, arr[:, 1] / med, ".", ms=2, color=c, alpha=0.5,
                  label=label, rasterized=True)
    ax_n.set_ylabel("field norm − median [%]")
    ax_n.set_xlabel("time [s]")
    ax_n.set_title(f"{sensor}: field norm before/after calibration")
    ax_n.grid(alpha=0.3)
    ax_n.legend(fontsize=8, loc="best")
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.axhline(0, color="k", lw=0.4)
    ax_p.axvline(0, color="k", lw=0.4)
    ax_p.set_xlabel("x / median norm")
    ax_p.set_ylabel("y / median norm")
    ax_p.set_title(f"x-y projection{f' ({unit})' if unit else ''}")
    ax_p.legend(fontsize=8, loc="best")
    return png_bytes(fig)


def odometry_figure(data: PlotData, sensor: str, t0: float, gains: str = "estimated"
                    ) -> bytes | None:
    """Plot the odometry-predicted speed (calibrated gains) against the estimated speed."""
    pred = data.get(f"odom/{sensor}/predicted")
    est = data.get(f"odom/{sensor}/estimated")
    if pred is None or est is None:
        return None
    t = data[f"odom/{sensor}/t"] - t0
    fig = new_figure(8.0, 3.8)
    ax1, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1),
                            gridspec_kw={"hspace": 0.12})
    ax1.plot(t, est, color=COLORS[0], lw=1.2, label="estimated forward speed")
    ax1.plot(t, pred, color=COLORS[4], lw=0.8, alpha=0.8,
             label=f"odometry with {gains} gains")
    ax1.set_ylabel("speed [m/s]")
    ax1.set_title(f"{sensor}: odometry-predicted vs estimated speed")
    ax1.legend(fontsize=8, loc="best")
    ax1.grid(alpha=0.3)
    ax2.plot(t, pred - est, ".", ms=2, color=COLORS[3], rasterized=True)
    ax2.set_ylabel("Δ [m/s]")
    ax2.set_xlabel("time [s]")
    ax2.grid(alpha=0.3)
    return png_bytes(fig)


def all_figures(trajectory: pd.DataFrame, residuals: pd.DataFrame | None, data: PlotData,
                gains: str = "estimated") -> list[tuple[str, str, bytes]]:
    """Return (section, caption, png) for every figure the inputs allow, in report order.

    ``gains`` says where the calibration came from ("estimated"; a track run: "held fixed").
    """
    t0 = _t_ref(trajectory)
    out: list[tuple[str, str, bytes]] = []

    def add(section: str, caption: str, png: bytes | None) -> None:
        if png is not None:
            out.append((section, caption, png))

    add("trajectory", "Top view: estimated trajectory, GNSS fixes, down-weighted fixes (red x).",
        top_view(trajectory, data))
    add("trajectory", "Altitude (estimate: base frame; GNSS: antenna, above it by the lever "
                      "arm) and speed over time.",
        altitude_speed(trajectory, data))
    if residuals is not None and len(residuals):
        for sensor in residuals["sensor"].drop_duplicates():
            add("residuals", f"{sensor}: whitened residuals (1.0 = the noise setting fits).",
                residual_figure(residuals, str(sensor), t0))
    add("imu", "IMU bias over time.", bias_figure(data, t0))
    for sensor in sensors_of(data, "mag"):
        cal = "" if gains == "estimated" else f" ({gains})"
        add("magnetometer", f"{sensor}: readings before and after calibration{cal}.",
            magnetometer_figure(data, sensor, t0))
    for sensor in sensors_of(data, "odom"):
        add("odometry", f"{sensor}: speed from the odometry with the {gains} gains vs the "
                        "estimated trajectory.", odometry_figure(data, sensor, t0, gains))
    return out


def describe(figures: list[tuple[str, str, bytes]]) -> dict[str, Any]:
    """Return counts per section (for messages and tests)."""
    counts: dict[str, Any] = {}
    for section, _, _ in figures:
        counts[section] = counts.get(section, 0) + 1
    return counts
