"""Track a log with a known calibration: batch smoothing, GNSS outages and their drift.

``roamcal track`` runs the calibrate graph with the calibration held fixed: the config's
``estimate:`` lists are emptied and its ``params`` set from calibration.yaml, so only the states
move — poses, velocities and the IMU biases, which stay time-varying (a random walk per
keyframe, started at the calibration's value). ``refine`` keeps the estimate lists, so the
calibration moves from the file's values.

GNSS outages (real gaps, or windows cut with ``drop_gnss``) are bridged by dead reckoning on the
calibrated odometry and IMU; per gap the report gives its length, the distance driven and, for
cut windows, the error against the fixes that were held out.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import pandas as pd
from gtsam.symbol_shorthand import B, V, X

from roamcal import geometry as geo
from roamcal import report as rp
from roamcal.checks import Check, CheckFailure, calibration_failures, run_checks
from roamcal.config import (
    Config,
    calibration_datum,
    load_calibration,
    load_config,
    merge_calibration,
    sensor_entries,
)
from roamcal.errors import RoamcalError, SolveError
from roamcal.models import SPECS
from roamcal.models.gnss import gnss_enu
from roamcal.models.sensor import key_index
from roamcal.models.twist import TwistSensor
from roamcal.report.calibration import check_lines
from roamcal.solution import Solution
from roamcal.stream import MeasurementStream, SensorData, SensorKind
from roamcal.units import parse_window
from roamcal.vehicle import extract as ex
from roamcal.vehicle.assemble import Reporting, assemble
from roamcal.vehicle.calibrate import initial_graph
from roamcal.vehicle.dead_reckoning import has_odometry
from roamcal.vehicle.graph import VehicleGraph, poses_of
from roamcal.vehicle.inputs import Inputs
from roamcal.vehicle.lm import LMResult, levenberg_marquardt, linear_system

Progress = Callable[[str, float | None], None]

#: IMU parameters that are states, not calibration: still estimated when the calibration is fixed.
STATE_PARAMS = ("gyro_bias", "accel_bias")
#: A GNSS gap is reported when fixes stop for longer than this many median periods (and > 1 s).
GAP_PERIODS = 5.0


class TrackError(RoamcalError):
    """The log, config and calibration do not fit together for tracking."""


class TrackMode(StrEnum):
    """How the trajectory is estimated."""

    BATCH = "batch"
    FIXED_LAG = "fixed-lag"


@dataclass(frozen=True)
class TrackOptions:
    """What ``roamcal track`` does beyond the config: mode, lag, refinement, cut GNSS windows."""

    mode: TrackMode = TrackMode.BATCH
    refine: bool = False
    lag_s: float = 5.0
    smoother: str = "incremental"  # incremental | batch (GTSAM's fixed-lag smoothers)
    drop_gnss: tuple[tuple[float, float], ...] = ()  # seconds from the log start
    sigmas: bool = True
    accept_checks: bool = False  # --accept-checks: failed built-in checks are warnings
    # the calibration file's own failed checks (roamcal.checks.calibration_failures)
    inherited_checks: tuple[CheckFailure, ...] = ()
    calibration_path: str | None = None  # where the calibration came from (checked: shows it)


@dataclass
class GapReport:
    """One GNSS gap: when, how long, how far driven, and how far the track drifted in it.

    Times are seconds from the log start. ``held_out`` counts the fixes cut from the window
    (``drop_gnss``); the errors are horizontal, antenna position against those fixes, so they
    hold the fixes' own noise: ``fix_sigma_m`` (the fixes' median horizontal sigma) and
    ``fix_residual_rms_m`` (horizontal RMS of the kept fixes' residuals) stand beside them.
    ``full_*_m`` are the horizontal departure, inside the window, of the base position from the
    batch track that kept every fix (same calibration): the drift without the fixes' noise.
    For real gaps nothing is known inside, and only the track's own sigma says how uncertain
    it is.
    """

    sensor: str
    t0_s: float
    t1_s: float
    duration_s: float
    distance_m: float
    cut: bool
    held_out: int = 0
    rms_m: float | None = None
    max_m: float | None = None
    end_m: float | None = None
    drift_pct: float | None = None
    max_sigma_m: float | None = None
    causal_end_m: float | None = None  # fixed-lag: causal error at the gap's last held-out fix
    dead_reckoning_m: float | None = None  # pure dead reckoning's error at the first fix after
    fix_sigma_m: float | None = None  # cut: the fixes' median horizontal sigma
    fix_residual_rms_m: float | None = None  # cut: horizontal RMS of the kept fixes' residuals
    full_rms_m: float | None = None  # cut: departure from the all-fixes batch track, RMS
    full_max_m: float | None = None  # ... its maximum
    full_end_m: float | None = None  # ... at the window's end

    def as_dict(self) -> dict[str, Any]:
        """Return the report as plain JSON values (None for unknowns)."""
        out: dict[str, Any] = {}
        for k, v in self.__dict__.items():
            if isinstance(v, float):
                out[k] = round(v, 4) if math.isfinite(v) else None
            else:
                out[k] = v
        return out


@dataclass
class TrackResult:
    """What a track run produced: the trajectory solution, gaps, and the fixed-lag replay."""

    solution: Solution
    config: Config
    stream: MeasurementStream
    options: TrackOptions
    gaps: list[GapReport] = field(default_factory=list)
    held_out: dict[str, SensorData] = field(default_factory=dict)
    fixed_lag: Any = None  # roamcal.vehicle.fixedlag.FixedLagResult in fixed-lag mode
    batch: Solution | None = None  # the batch track (fixed-lag mode compares against it)
    full: Solution | None = None  # with drop_gnss: the batch track that used every fix
    calibration_path: Path | None = None  # the calibration.yaml the run held fixed
    logs: list[Path] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    out_dir: Path | None = None
    files: list[Path] = field(default_factory=list)


# ----------------------------------------------------------------------------- config


def parse_windows(texts: Sequence[str]) -> tuple[tuple[float, float], ...]:
    """Parse ``T0:T1`` windows (seconds from the log start); TrackError naming a bad one."""
    out = []
    for text in texts:
        try:
            out.append(parse_window(text))
        except ValueError as err:
            if str(err) == "format":
                raise TrackError(f"--drop-gnss {text!r}: expected T0:T1 in seconds from the log "
                                 f"start, e.g. 120:150") from None
            raise TrackError(f"--drop-gnss {text!r}: expected 0 <= T0 < T1 (seconds from the "
                             f"log start)") from None
    return tuple(sorted(out))


def default_config_path(calibration: str | Path) -> Path | None:
    """Return the config.used.yaml that calibrate wrote beside a calibration.yaml, if any."""
    p = Path(calibration).with_name("config.used.yaml")
    return p if p.is_file() else None


def check_match(config: Config, doc: dict[str, Any], where: str, refine: bool = False) -> None:
    """Check that the config's sensors and the calibration's are the same ones (TrackError).

    A sensor of the calibration that the config lacks, a sensor of the config (with
    parameters) that the calibration lacks, or one whose kind differs, is an error naming it.
    With ``refine`` a new sensor is allowed: it starts from the config's values.
    """
    cal = sensor_entries(doc)
    shared = [n for n in config.sensors if n in cal]
    if not shared:
        raise TrackError(
            f"{where}: the calibration's sensors ({', '.join(cal) or 'none'}) share none with "
            f"the log's config ({', '.join(config.sensors)}): was it made for another vehicle? "
            f"Pass --config with the calibrated sensors' names")
    for name in shared:
        kind = cal[name].get("kind")
        if kind is not None and kind != config.sensors[name].kind.value:
            raise TrackError(f"{where}: sensor {name!r} is {kind} in the calibration but "
                             f"{config.sensors[name].kind.value} in the config: fix its kind")
    missing = [n for n in cal if n not in config.sensors]
    if missing:
        raise TrackError(
            f"{where}: calibrated sensor(s) {', '.join(missing)} are not in the config for "
            f"this log; add them (with their topic/file) or pass a --config naming the sensors "
            f"this log has, leaving out those it lacks")
    new = [n for n, c in config.sensors.items()
           if n not in cal and SPECS[c.kind].params and not refine]
    if new:
        labels = ", ".join(f"{n} ({config.sensors[n].kind.value}, "
                           f"{config.sensors[n].source_label})" for n in new)
        raise TrackError(
            f"{where}: sensor(s) {labels} are not in the calibration: calibrate them first "
            f"(roamcal calibrate), pass --refine to estimate them from the config's values, or "
            f"drop them from the config")


def tracking_config(config: Config, calibration: dict[str, Any] | str | Path, *,
                    refine: bool = False, where: str | None = None) -> tuple[Config, list[str]]:
    """Return the config with the calibration's values, estimating only states unless refining.

    Returns the config and the calibration entries it skipped (``sensor.param``).
    """
    doc = calibration if isinstance(calibration, dict) else load_calibration(calibration)
    if where is None:
        where = "<calibration>" if isinstance(calibration, dict) else str(calibration)
    check_match(config, doc, where, refine)
    merged, skipped = merge_calibration(config, doc)
    datum = calibration_datum(doc)
    if merged.datum is None and datum is not None:
        merged = replace(merged, datum=datum)
    if refine:
        return merged, skipped
    sensors = {}
    for name, sc in merged.sensors.items():
        keep = tuple(p for p in STATE_PARAMS if sc.kind == SensorKind.IMU)
        sensors[name] = replace(sc, estimate=keep)
    return replace(merged, sensors=sensors), skipped


def load_tracking_config(calibration: str | Path, config_path: str | Path | None
                         ) -> Config | None:
    """Return the config named, else the calibration's config.used.yaml, else None (auto)."""
    path = Path(config_path) if config_path is not None else default_config_path(calibration)
    return load_config(path) if path is not None else None


# ----------------------------------------------------------------------------- GNSS windows


def drop_gnss(stream: MeasurementStream, windows: Sequence[tuple[float, float]]
              ) -> tuple[MeasurementStream, dict[str, SensorData]]:
    """Return the stream without GNSS fixes inside the windows, and the fixes held out."""
    if not windows:
        return stream, {}
    t0 = stream.t0_ns
    out = MeasurementStream()
    held: dict[str, SensorData] = {}
    for name, data in stream.items():
        if data.kind != SensorKind.GNSS:
            out.sensors[name] = data
            continue
        rel = (data.t_ns - t0) * 1e-9
        cut = np.zeros(len(data), bool)
        for a, b in windows:
            cut |= (rel >= a) & (rel < b)
        keep = SensorData(name, data.kind, data.table[~cut].reset_index(drop=True), data.source,
                          data.drops, list(data.warnings), dict(data.units))
        out.sensors[name] = keep
        held[name] = SensorData(name, data.kind, data.table[cut].reset_index(drop=True),
                                data.source, units=dict(data.units))
    span = (stream.t1_ns - t0) * 1e-9
    for a, _b in windows:
        if a >= span:
            raise TrackError(f"--drop-gnss {a:g}:{_b:g}: the log lasts only {span:.1f} s")
    return out, held


def fix_gaps(t: np.ndarray) -> tuple[np.ndarray, float]:
    """Return the indices i of fix gaps (t[i] → t[i+1]) and the gap limit in seconds.

    A gap is a pause of more than :data:`GAP_PERIODS` median periods and more than 1 s.
    """
    if len(t) < 2:
        return np.zeros(0, dtype=np.int64), math.inf
    d = np.diff(t)
    limit = max(1.0, GAP_PERIODS * float(np.median(d)))
    return np.flatnonzero(d > limit), limit


def gnss_gaps(t_s: np.ndarray, windows: Sequence[tuple[float, float]], t_log0: float
              ) -> list[tuple[float, float, bool]]:
    """Return GNSS gaps (t0, t1, cut) in seconds since ``t_log0``: cut windows and real gaps."""
    rel = np.asarray(t_s, float) - t_log0
    out: list[tuple[float, float, bool]] = []
    if len(rel) >= 2:
        gaps, limit = fix_gaps(rel)
        for i in gaps:
            a, b = float(rel[i]), float(rel[i + 1])
            if not any(w0 - limit <= a and b <= w1 + limit for w0, w1 in windows):
                out.append((a, b, False))
    out.extend((float(a), float(b), True) for a, b in windows)
    return sorted(out)


# ----------------------------------------------------------------------------- batch


@dataclass
class BatchTrack:
    """The solved batch graph, kept so fixed-lag runs and residuals can reuse it."""

    vg: VehicleGraph
    values: gtsam.Values
    solution: Solution
    noise_factors: dict[str, np.ndarray] = field(default_factory=dict)  # effective/set


def _fix_gaps(inp: Inputs) -> list[tuple[int, int]]:
    """Return keyframe index pairs (a, b) around each gap of the first position source."""
    t_fix = inp.first_fixes
    out = []
    for i in fix_gaps(t_fix)[0]:
        a, b = key_index(inp.t_key, t_fix[i:i + 2])
        if b - a > 1:
            out.append((int(a), int(b)))
    return out


def _odometry_delta(vg: VehicleGraph) -> tuple[TwistSensor, np.ndarray] | None:
    """Return the first odometry sensor and its calibrated motion per interval, if any."""
    for s in vg.sensors:
        if isinstance(s, TwistSensor):
            return s, s.motion(np.zeros(vg.layout.dim))
    return None


def dead_reckon(vg: VehicleGraph, values: gtsam.Values, a: int, b: int,
                odo: tuple[TwistSensor, np.ndarray] | None
                ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Propagate keyframe a's state to b without fixes; return rotations and positions a..b.

    Rotation from the IMU preintegration (biases from ``values``), position from the calibrated
    odometry's motion per interval (the IMU's where the odometer has no readings).
    """
    rot, pos = poses_of(values)
    t_key = vg.inputs.t_key
    r = [rot[a]]
    p = [pos[a]]
    vel = values.atVector(V(a))
    for k in range(a, b):
        state = gtsam.NavState(gtsam.Rot3(r[-1]), p[-1], vel)
        nxt = vg.imu.pim[k].predict(state, values.atConstantBias(B(k)))
        r_next = nxt.pose().rotation().matrix()
        if odo is not None and odo[0].pieces.covered[k]:
            s, delta = odo
            d_s = np.array([delta[k, 0], delta[k, 1], 0.0])
            step = r[-1] @ (s.r_bs @ d_s + s.t_bs) - r_next @ s.t_bs
            p.append(p[-1] + step)
            vel = step / (t_key[k + 1] - t_key[k])
        else:
            p.append(nxt.pose().translation())
            vel = nxt.velocity()
        r.append(r_next)
    return r, p


def _fix_span(inp: Inputs) -> tuple[int, int] | None:
    """Return the keyframes of the first and last position fix (None without fixes)."""
    t_fix = inp.first_fixes
    if not len(t_fix):
        return None
    a, b = key_index(inp.t_key, np.array([t_fix.min(), t_fix.max()]))
    return int(a), int(b)


def _reckon_back(vg: VehicleGraph, values: gtsam.Values, b: int,
                 odo: tuple[TwistSensor, np.ndarray]) -> None:
    """Replace the guess before keyframe b by dead reckoning backwards from b (odometry)."""
    rot, pos = poses_of(values)
    t_key = vg.inputs.t_key
    s, delta = odo
    r_next, p_next = rot[b], pos[b]
    for k in range(b - 1, -1, -1):
        r_k = r_next @ vg.imu.pim[k].deltaRij().matrix().T
        if s.pieces.covered[k]:
            d_s = np.array([delta[k, 0], delta[k, 1], 0.0])
            p_k = p_next - (r_k @ (s.r_bs @ d_s + s.t_bs) - r_next @ s.t_bs)
        else:
            p_k = p_next
        values.update(X(k), gtsam.Pose3(gtsam.Rot3(r_k), p_k))
        values.update(V(k), (p_next - p_k) / (t_key[k + 1] - t_key[k]))
        r_next, p_next = r_k, p_k


def bridge_gaps(vg: VehicleGraph) -> int:
    """Dead-reckon the initial guess through position-fix gaps; return the keyframes changed.

    The initial guess interpolates fixes straight across a gap, heading included, which a long
    outage in a turn leaves too far off for Levenberg–Marquardt. Inside each gap the state is
    dead-reckoned (:func:`dead_reckon`), then the mismatch at the gap's end is spread linearly
    over the gap; before the first fix (a log starting without GNSS) it is dead-reckoned
    backwards on the odometry, after the last one forwards.
    """
    inp = vg.inputs
    values = vg.values
    rot, pos = poses_of(values)
    odo = _odometry_delta(vg)
    changed = 0
    t_key = inp.t_key
    n = vg.n_keyframes
    for a, b in _fix_gaps(inp):
        r, p = dead_reckon(vg, values, a, b, odo)
        frac = (t_key[a:b + 1] - t_key[a]) / (t_key[b] - t_key[a])
        dp = pos[b] - p[-1]
        dphi = geo.so3_log(rot[b] @ r[-1].T)
        for i, k in enumerate(range(a + 1, b), start=1):
            rk = geo.so3_exp(frac[i] * dphi) @ r[i]
            pk = p[i] + frac[i] * dp
            values.update(X(k), gtsam.Pose3(gtsam.Rot3(rk), pk))
            vk = (p[i + 1] + frac[i + 1] * dp - pk) / (t_key[k + 1] - t_key[k])
            values.update(V(k), vk)
            changed += 1
    span = _fix_span(inp)
    if span is None or odo is None:
        return changed
    first, last = span
    if t_key[first] - t_key[0] > 1.0:
        _reckon_back(vg, values, first, odo)
        changed += first
    if t_key[-1] - t_key[last] > 1.0:
        r, p = dead_reckon(vg, values, last, n - 1, odo)
        for i, k in enumerate(range(last + 1, n), start=1):
            values.update(X(k), gtsam.Pose3(gtsam.Rot3(r[i]), p[i]))
            values.update(V(k), (p[i] - p[i - 1]) / (t_key[k] - t_key[k - 1]))
        changed += n - 1 - last
    return changed


def dead_reckoning_drift(vg: VehicleGraph, values: gtsam.Values
                         ) -> list[tuple[float, float, float]]:
    """Return (t0, t1, drift_m) per fix gap: dead-reckoned from the solved state at its start.

    drift_m is the horizontal distance between the dead-reckoned antenna at the first fix after
    the gap and that fix: what a tracker without GNSS would have been off by. Times are epoch
    seconds of the two keyframes.
    """
    inp = vg.inputs
    if not inp.gnss:
        return []
    g = inp.gnss[0]
    odo = _odometry_delta(vg)
    out = []
    for a, b in _fix_gaps(inp):
        r, p = dead_reckon(vg, values, a, b, odo)
        lever = vg.gnss[0].lever(values)
        i = int(np.argmin(np.abs(g.t_s - inp.t_key[b])))
        ant = p[-1] + r[-1] @ lever
        t0 = inp.t0_ns * 1e-9
        out.append((t0 + float(inp.t_key[a]), t0 + float(inp.t_key[b]),
                    float(np.hypot(*(ant[:2] - g.enu[i, :2])))))
    return out


def batch_track(stream: MeasurementStream, config: Config, *, sigmas: bool = True,
                progress: Progress | None = None) -> BatchTrack:
    """Solve the vehicle graph over the whole log; return the graph, values and solution.

    The same steps as :func:`roamcal.vehicle.calibrate.calibrate` and its one assembly, plus
    position sigmas per keyframe from the final linear system.
    """
    tic = time.perf_counter()
    step = progress or (lambda stage, frac: None)
    vg, _ = initial_graph(stream, config, step)
    if vg.has_imu:  # without IMU the start is the odometry's from the nearest pose already
        bridge_gaps(vg)
    step("solve", 0.0)
    res = levenberg_marquardt(vg, config.solver.max_iterations,
                              config.solver.relative_tolerance, step,
                              verbose=config.solver.verbose)
    step("marginals", 0.0)
    sol = assemble(vg, res, Reporting("LevenbergMarquardt batch track", sigmas=False,
                                      calibration_notes=False, field_spread=False,
                                      effective_sigmas=False),
                   started=tic)
    moved = {p.key for p in sol.params if p.estimated} - _state_keys(config)
    sol.solver.method += f" (calibration {'refined' if moved else 'fixed'})"
    factors = ex.noise_factors(vg, sol.residuals)
    if sigmas:
        sol.trajectory = track_sigmas(vg, res, factors)
        sol.notes.extend(ex.noise_notes(factors, "position sigmas"))
    sol.extras["noise_factors"] = {k: [round(float(x), 3) for x in v]
                                        for k, v in factors.items()}
    step("done", 1.0)
    return BatchTrack(vg, res.values, sol, factors)


def track_sigmas(vg: VehicleGraph, res: LMResult, factors: dict[str, np.ndarray]
                 ) -> pd.DataFrame:
    """Return the trajectory with position sigmas at every keyframe, at the effective noise.

    The marginals come from the system linearised at the solution with each GNSS and odometry
    sensor's sigmas times its factor (:func:`roamcal.vehicle.extract.effective_noise_graph`);
    the solve's own undamped system when no factor exceeds 1.
    """
    if vg.n_keyframes > ex.MAX_SIGMA_KEYFRAMES:
        return ex.trajectory_table(vg, res.values, None)
    if not any(np.any(f > 1.0) for f in factors.values()):
        return ex.trajectory_table(vg, res.values, res.linear, None)
    cov = ex.effective_noise_graph(vg, factors)
    traj = ex.trajectory_table(cov, res.values, linear_system(cov, res.values), None)
    if "sigma_x" not in traj:  # degenerate at the effective noise: the solve's own sigmas
        traj = ex.trajectory_table(vg, res.values, res.linear, None)
    return traj


def _state_keys(config: Config) -> set[str]:
    """Return ``imu.gyro_bias`` etc.: estimated keys that are states, not calibration."""
    return {f"{n}.{p}" for n, c in config.sensors.items() if c.kind == SensorKind.IMU
            for p in STATE_PARAMS}


# ----------------------------------------------------------------------------- drift


def antenna_positions(traj: pd.DataFrame, lever: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Return the antenna's ENU position at times ``t_s`` (trajectory interpolated, SLERP-free)."""
    t = traj["t"].to_numpy(float)
    pos = np.column_stack([np.interp(t_s, t, traj[a].to_numpy(float)) for a in "xyz"])
    q = np.column_stack([np.interp(t_s, t, traj[a].to_numpy(float))
                         for a in ("qw", "qx", "qy", "qz")])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return pos + geo.quat_to_matrix(q) @ np.asarray(lever, float)


def taken_at(solution: Solution, sensor: str, stamps_s: np.ndarray) -> np.ndarray:
    """Return when readings stamped ``stamps_s`` were taken, on the IMU clock (stamp − offset)."""
    try:
        offset = float(np.asarray(solution.param(sensor, "time_offset").value).ravel()[0])
    except KeyError:
        offset = 0.0
    return stamps_s - offset


def fix_noise(solution: Solution, sensor: str) -> tuple[float | None, float | None]:
    """Return the fixes' median horizontal sigma and their horizontal residual RMS (m).

    Both from the solution's GNSS residuals (sigma = residual / whitened residual per axis).
    """
    res = solution.residuals.get(sensor)
    if res is None or not len(res.table):
        return None, None
    tab = res.table
    e, n = tab["e"].to_numpy(float), tab["n"].to_numpy(float)
    rms = float(np.sqrt(np.mean(e ** 2 + n ** 2)))
    with np.errstate(divide="ignore", invalid="ignore"):
        sig = np.hypot(e / tab["w_e"].to_numpy(float), n / tab["w_n"].to_numpy(float))
    sig = np.abs(sig[np.isfinite(sig)])
    return (float(np.median(sig)) if len(sig) else None), rms


def window_departure(traj: pd.DataFrame, ref: pd.DataFrame, ta: float, tb: float
                     ) -> tuple[float, float, float] | None:
    """Return the horizontal RMS, max and last departure (m) of ``traj`` from ``ref`` in [ta, tb].

    Base positions at ``traj``'s keyframes inside the window (epoch seconds), ``ref``
    interpolated to them; None when no keyframe falls inside.
    """
    t = traj["t"].to_numpy(float)
    inside = (t >= ta) & (t <= tb)
    if not inside.any():
        return None
    ts = t[inside]
    tr = ref["t"].to_numpy(float)
    d = np.hypot(*(traj.loc[inside, a].to_numpy(float) - np.interp(ts, tr, ref[a].to_numpy(float))
                   for a in "xy"))
    return float(np.sqrt(np.mean(d ** 2))), float(d.max()), float(d[-1])


def drift_report(solution: Solution, stream: MeasurementStream,
                 held: dict[str, SensorData], windows: Sequence[tuple[float, float]],
                 causal: pd.DataFrame | None = None,
                 dead: Sequence[tuple[float, float, float]] = (),
                 full: pd.DataFrame | None = None) -> list[GapReport]:
    """Return one :class:`GapReport` per GNSS gap of the tracked stream.

    ``dead`` is :func:`dead_reckoning_drift` of the batch track (first GNSS sensor's gaps);
    ``full`` is the trajectory of the batch track that kept every fix (cut windows are
    compared with it).
    """
    traj = solution.trajectory
    t0_log = stream.t0_ns * 1e-9
    t = traj["t"].to_numpy(float)
    xy = traj[["x", "y"]].to_numpy(float)
    seg = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
    out = []
    for data in stream.of_kind(SensorKind.GNSS):
        lever = solution.param(data.name, "lever_arm").value
        for a, b, cut in gnss_gaps(data.t_s, windows if data.name in held else (), t0_log):
            ta, tb = t0_log + a, t0_log + b
            dist = float(np.interp(tb, t, seg) - np.interp(ta, t, seg))
            rep = GapReport(data.name, a, b, b - a, dist, cut)
            for d0, d1, drift in dead:
                if d0 <= tb and d1 >= ta and min(d1, tb) - max(d0, ta) > 0.5 * (tb - ta):
                    rep.dead_reckoning_m = drift
            inside = (t >= ta) & (t <= tb)
            if "sigma_x" in traj.columns and inside.any():
                s = np.hypot(traj["sigma_x"].to_numpy(float), traj["sigma_y"].to_numpy(float))
                rep.max_sigma_m = float(np.max(s[inside]))
            h = held.get(data.name)
            if cut and h is not None and len(h):
                sel = (h.t_s >= ta) & (h.t_s < tb) & (h.t_s >= t[0]) & (h.t_s <= t[-1])
                if sel.any():
                    enu = gnss_enu(SensorData(data.name, h.kind, h.table[sel], h.source),
                                      solution.datum)
                    ts = taken_at(solution, data.name, h.t_s[sel])
                    err = np.hypot(*(antenna_positions(traj, lever, ts)[:, :2]
                                     - enu[:, :2]).T)
                    rep.held_out = int(sel.sum())
                    rep.rms_m = float(np.sqrt(np.mean(err ** 2)))
                    rep.max_m = float(err.max())
                    rep.end_m = float(err[-1])
                    rep.drift_pct = 100.0 * rep.max_m / dist if dist > 1.0 else None
                    if causal is not None:
                        ce = np.hypot(*(antenna_positions(causal, lever, ts[-1:])[:, :2]
                                        - enu[-1:, :2]).T)
                        rep.causal_end_m = float(ce[0])
                    rep.fix_sigma_m, rep.fix_residual_rms_m = fix_noise(solution, data.name)
            dep = window_departure(traj, full, ta, tb) if cut and full is not None else None
            if dep is not None:
                rep.full_rms_m, rep.full_max_m, rep.full_end_m = dep
            out.append(rep)
    return out


# ----------------------------------------------------------------------------- outputs

#: Every file a track run may write (those it does not make this time are removed).
TRACK_FILES = (rp.TRAJECTORY_FILE, rp.TUM_FILE, rp.KML_FILE, rp.GEOJSON_FILE, rp.RESIDUALS_FILE,
               rp.RESIDUALS_CSV_FILE, rp.PLOTDATA_FILE, rp.CONFIG_USED_FILE,
               rp.ESTIMATE_MCAP_FILE, *rp.CAUSAL_FILES, rp.REPORT_FILE, rp.TRACK_FILE)


def report_doc(result: TrackResult) -> dict[str, Any]:
    """Return track.json: mode, solver, GNSS gaps with their drift, fixed-lag latency/departure."""
    from roamcal import __version__
    from roamcal.report.calibration import plain

    sol = result.solution
    s = sol.solver
    doc: dict[str, Any] = {} if sol.checks is None else {"checks": sol.checks.as_doc()}
    doc |= {
        "roamcal_version": __version__,
        "mode": result.options.mode.value,
        "calibration": "refined" if result.options.refine else "fixed",
        "calibration_file": (str(result.calibration_path) if result.calibration_path is not None
                             else None),
        "logs": [p.name for p in result.logs],
        "keyframes": int(s.n_keyframes),
        "span_s": float(sol.trajectory["t"].iloc[-1] - sol.trajectory["t"].iloc[0]),
        "solver": {"method": s.method, "iterations": int(s.iterations),
                   "converged": bool(s.converged), "seconds": round(float(s.seconds), 3)},
        "drop_gnss": [list(w) for w in result.options.drop_gnss],
        "gnss_gaps": [g.as_dict() for g in result.gaps],
        "seconds": {k: round(v, 3) for k, v in result.seconds.items()},
        "notes": list(sol.notes),
        "skipped_calibration_entries": list(result.skipped),
    }
    if result.options.refine:
        doc["refined"] = {p.key: {"value": plain(p.value), "sigma": plain(p.sigma)}
                          for p in sol.params if p.estimated}
    fl = result.fixed_lag
    if fl is not None:
        doc["fixed_lag"] = {"smoother": fl.smoother, "lag_s": fl.lag_s,
                            "latency_ms": {k: round(v, 3) if isinstance(v, float) else v
                                           for k, v in fl.latency_stats().items()},
                            "departure_from_batch_m": {k: round(v, 4)
                                                       for k, v in fl.departure.items()}}
    return doc


def fix_noise_text(g: GapReport) -> str:
    """Return '(fixes' own noise: ...)' for a cut window's figures, or '' without them."""
    parts = []
    if g.fix_sigma_m is not None:
        parts.append(f"sigma {g.fix_sigma_m:.2f} m")
    if g.fix_residual_rms_m is not None:
        parts.append(f"residual rms {g.fix_residual_rms_m:.2f} m")
    return f" (the fixes' own horizontal noise: {', '.join(parts)})" if parts else ""


def summary_lines(result: TrackResult) -> list[str]:
    """Return the lines ``roamcal track`` prints: solve, gaps and drift, fixed-lag figures."""
    sol = result.solution
    traj = sol.trajectory
    span = float(traj["t"].iloc[-1] - traj["t"].iloc[0])
    xy = traj[["x", "y"]].to_numpy(float)
    dist = float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))
    b = result.batch.solver if result.batch is not None else sol.solver
    lines = check_lines(sol.checks)
    lines += [f"{result.options.mode.value} track: {len(traj)} keyframes over {span:.1f} s, "
             f"{dist:.0f} m driven; calibration "
             f"{'refined' if result.options.refine else 'fixed'}; batch solve "
             f"{b.iterations} iterations, {'converged' if b.converged else 'NOT converged'} "
             f"in {b.seconds:.2f} s"]
    for g in result.gaps:
        what = "cut" if g.cut else "gap"
        line = (f"GNSS {what} {g.sensor} {g.t0_s:.1f}-{g.t1_s:.1f} s ({g.duration_s:.1f} s, "
                f"{g.distance_m:.0f} m driven)")
        if g.rms_m is not None:
            line += (f": vs {g.held_out} held-out fixes rms {g.rms_m:.2f} m, max {g.max_m:.2f} m"
                     f", at the end {g.end_m:.2f} m")
            if g.drift_pct is not None:
                line += f" ({g.drift_pct:.2f} % of distance)"
            if g.causal_end_m is not None:
                line += f"; causal at the end {g.causal_end_m:.2f} m"
            line += fix_noise_text(g)
        elif g.max_sigma_m is not None:
            line += f": position sigma up to {g.max_sigma_m:.2f} m"
        if g.dead_reckoning_m is not None:
            line += f"; dead reckoning alone {g.dead_reckoning_m:.2f} m off at the next fix"
        lines.append(line)
        if g.full_max_m is not None:
            lines.append(f"  vs the batch track with every fix (same calibration): max "
                         f"{g.full_max_m:.3f} m, rms {g.full_rms_m:.3f} m, at the end "
                         f"{g.full_end_m:.3f} m")
    fl = result.fixed_lag
    if fl is not None:
        lat = fl.latency_stats()
        d = fl.departure
        lines.append(f"fixed-lag ({fl.smoother}, lag {fl.lag_s:g} s): {lat['updates']} updates,"
                     f" latency p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms, max "
                     f"{lat['max_ms']:.2f} ms")
        if d:
            lines.append(f"departure from the batch track: causal rms {d['causal_rms_m']:.3f} m"
                         f" (max {d['causal_max_m']:.2f} m), smoothed rms "
                         f"{d['smoothed_rms_m']:.3f} m (max {d['smoothed_max_m']:.2f} m)")
    lines.extend(f"note: {n}" for n in sol.notes)
    return lines


def write_outputs(out_dir: str | Path, result: TrackResult) -> list[Path]:
    """Write the track's files into ``out_dir`` through a staging folder; return their paths.

    trajectory.csv/.tum/.kml/.geojson hold the smoothed track (batch, or the fixed-lag
    smoother's final estimates); in fixed-lag mode trajectory_causal.csv/.tum hold what was
    known at each instant. The same writers and staging as calibrate
    (:func:`roamcal.report.write_staged`), estimate.mcap included, plus track.json and the
    track's report.html; a calibrate run's calibration.yaml in the folder is left alone.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise TrackError(f"{out}: exists and is not a folder; pass another --out")
    return rp.write_staged(out, lambda stage: _write_track(stage, result), TRACK_FILES)


def _write_track(stage: Path, result: TrackResult) -> list[str]:
    """Write every track file into the staging folder; return their names, track.json last."""
    import json

    from roamcal.fsutil import atomic_write_text
    from roamcal.report import foxglove, html, tum
    from roamcal.report import trajectory as trajfile

    sol = result.solution
    rp.write_run_files(stage, sol, result.config, result.stream)
    foxglove.write_estimate_mcap(stage / rp.ESTIMATE_MCAP_FILE, sol, result.stream,
                                 result.config)
    if result.fixed_lag is not None:
        causal = result.fixed_lag.causal
        csv_name, tum_name = rp.CAUSAL_FILES
        trajfile.write_trajectory(stage / csv_name, causal)
        tum.write_tum(stage / tum_name, causal)
    atomic_write_text(stage / rp.TRACK_FILE, json.dumps(report_doc(result), indent=2) + "\n")
    html.write_report(stage)
    names = [n for n in TRACK_FILES if (stage / n).exists() and n != rp.TRACK_FILE]
    return [*names, rp.TRACK_FILE]


# ----------------------------------------------------------------------------- entry point


def track_stream(stream: MeasurementStream, config: Config, options: TrackOptions = TrackOptions(),
                 progress: Progress | None = None) -> TrackResult:
    """Track a stream whose config already holds the calibration (see :func:`tracking_config`)."""
    if not stream.of_kind(SensorKind.GNSS) and not stream.of_kind(SensorKind.POSE) and not (
            stream.of_kind(SensorKind.IMU) and has_odometry(config)):
        raise SolveError("the log has no GNSS or pose sensor, and no IMU and wheel odometry to "
                         "dead-reckon with: tracking needs a position source or both")
    if options.drop_gnss and not stream.of_kind(SensorKind.GNSS):
        raise TrackError("--drop-gnss cuts GNSS fixes and this log has no GNSS sensor (its "
                         "position comes from poses or dead reckoning); leave --drop-gnss out")
    seconds: dict[str, float] = {}
    cut, held = drop_gnss(stream, options.drop_gnss)
    for name, d in cut.items():
        if d.kind == SensorKind.GNSS and len(d) < 5:
            raise TrackError(f"--drop-gnss leaves GNSS sensor {name!r} with {len(d)} fixes: "
                             f"keep some fixes before and after the cut")
    if options.mode == TrackMode.FIXED_LAG:  # before the batch solve: the rate bounds spacing
        from roamcal.vehicle.fixedlag import check_lag

        check_lag(options.lag_s, 1.0 / config.keyframe_rate)
    tic = time.perf_counter()
    bt = batch_track(cut, config, sigmas=options.sigmas, progress=progress)
    seconds["batch"] = time.perf_counter() - tic
    result = TrackResult(solution=bt.solution, config=config, stream=cut, options=options,
                         held_out=held, batch=bt.solution, seconds=seconds)
    causal = None
    if options.mode == TrackMode.FIXED_LAG:
        from roamcal.vehicle import fixedlag

        # the tracker counts each sensor at its effective noise (the batch sigmas' factors)
        vg = ex.effective_noise_graph(bt.vg, bt.noise_factors)
        if options.refine:  # the calibration moved in batch: replay with the refined values
            from roamcal.report.calibration import calibration_doc

            fixed, _ = tracking_config(config, calibration_doc(bt.solution, config=config))
            vg = ex.effective_noise_graph(initial_graph(cut, fixed, lambda stage, frac: None)[0],
                                          bt.noise_factors)
        tic = time.perf_counter()
        fl = fixedlag.replay(vg, lag_s=options.lag_s, smoother=options.smoother,
                             batch=bt.solution.trajectory, progress=progress,
                             sigmas=options.sigmas)
        seconds["fixed_lag"] = time.perf_counter() - tic
        result.fixed_lag = fl
        result.solution = fixedlag.as_solution(fl, vg, bt.solution)
        causal = fl.causal
    dead = dead_reckoning_drift(bt.vg, bt.values)
    if held:
        tic = time.perf_counter()
        result.full = full_track(stream, config, bt.solution, options.refine)
        seconds["full_batch"] = time.perf_counter() - tic
    result.gaps = drift_report(result.solution, cut, held, options.drop_gnss, causal, dead,
                               result.full.trajectory if result.full is not None else None)
    checks = run_checks(result.solution, config, stream=cut, accepted=options.accept_checks)
    if options.calibration_path is not None:  # the calibration's own failures carry over
        checks = replace(checks, failed=(*options.inherited_checks, *checks.failed),
                         checked={**checks.checked,
                                  Check.CALIBRATION.value: [options.calibration_path]})
    result.solution.checks = checks
    return result


def full_track(stream: MeasurementStream, config: Config, cut: Solution, refine: bool
               ) -> Solution:
    """Return the batch track of the whole stream, every fix kept, with the same calibration.

    With ``refine`` the calibration the cut run refined is held fixed, so both tracks share it.
    """
    if refine:
        from roamcal.report.calibration import calibration_doc

        config, _ = tracking_config(config, calibration_doc(cut, config=config))
    return batch_track(stream, config, sigmas=False).solution


def track(logs: Sequence[str | Path], calibration: str | Path, config: Config | None = None,
          options: TrackOptions = TrackOptions(), out_dir: str | Path | None = None, *,
          progress: Progress | None = None) -> TrackResult:
    """Read the logs, apply the calibration, track, and write the outputs if ``out_dir``."""
    from roamcal.errors import LogReadError
    from roamcal.io import load_stream

    if not logs:
        raise RoamcalError("no log given")
    doc = load_calibration(calibration)
    tic = time.perf_counter()
    if config is None:
        config = load_tracking_config(calibration, None)
    if config is not None:
        check_match(config, doc, str(calibration), options.refine)
    try:
        stream = load_stream(list(logs), config)
    except LogReadError as err:
        if config is None or "no data for configured sensor" not in str(err):
            raise
        raise TrackError(f"{err}; if this log lacks them, pass a --config without those "
                         f"sensors") from None
    if config is None:
        from roamcal.pipeline import config_from_stream

        config = config_from_stream(stream)
    cfg, skipped = tracking_config(config, doc, refine=options.refine, where=str(calibration))
    load_s = time.perf_counter() - tic
    options = replace(options, calibration_path=str(calibration),
                      inherited_checks=tuple(calibration_failures(doc, str(calibration))))
    result = track_stream(stream, cfg, options, progress)
    result.skipped = skipped
    result.seconds["load"] = load_s
    result.calibration_path = Path(calibration)
    result.logs = [Path(p) for p in logs]
    if out_dir is not None:
        tic = time.perf_counter()
        result.out_dir = Path(out_dir)
        result.files = write_outputs(out_dir, result)
        result.seconds["write"] = time.perf_counter() - tic
    return result
