"""Build the vehicle factor graph: pose/velocity/bias nodes per keyframe, calibration nodes.

The only module that builds GTSAM graphs for the vehicle. Keys: ``X(k)`` Pose3 (base frame in
ENU), ``V(k)`` world velocity, ``B(k)`` IMU bias at keyframe k; ``c0`` one Vector of every
estimated odometry/magnetometer parameter (layout in :class:`CalibLayout`); ``l<i>`` the lever
arm (Point3) of GNSS sensor i.

C++ factors (CombinedImuFactor, GPSFactorArm[Calib], pose and calibration priors) live in a
NonlinearFactorGraph. Odometry-type sensors at 50 Hz are not per-sample factors: their readings
are integrated per keyframe interval with numpy (``models.factors``) and re-linearised in bulk
each iteration by the solver, one JacobianFactor per interval over (X_k, X_k+1, c0).

Keyframes sit at every position fix (GNSS/pose), plus evenly spaced fill so no gap exceeds
1/keyframe_rate: a fix is used at its own time, never snapped to a neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from roamcal import geometry as geo
from roamcal.config import Config, Datum, SensorConfig
from roamcal.errors import SolveError
from roamcal.models import SPECS, ackermann, diff_drive, gnss, imu, magnetometer, odometry, pose
from roamcal.models import factors as fx
from roamcal.stream import MeasurementStream, SensorData, SensorKind

C_KEY = gtsam.Symbol("c", 0).key()
TWIST_KINDS = (SensorKind.ACKERMANN, SensorKind.DIFF_DRIVE, SensorKind.ODOMETRY)
POSITION_KINDS = (SensorKind.GNSS, SensorKind.POSE)


def lever_key(i: int) -> int:
    """Return the key of GNSS sensor i's lever arm."""
    return gtsam.Symbol("l", i).key()


# ----------------------------------------------------------------------------- calibration layout


@dataclass(frozen=True)
class CalibEntry:
    """One estimated parameter's slot in the calibration vector c0."""

    sensor: str
    param: str
    start: int
    size: int


@dataclass
class CalibLayout:
    """Where each estimated Python-side parameter lives in c0, with its initial value and prior."""

    entries: list[CalibEntry] = field(default_factory=list)
    initial: list[float] = field(default_factory=list)
    prior_sigma: list[float] = field(default_factory=list)

    @property
    def dim(self) -> int:
        """Length of c0."""
        return len(self.initial)

    def add(self, sensor: str, param: str, value: np.ndarray, sigma: np.ndarray) -> CalibEntry:
        """Append a parameter and return its entry."""
        e = CalibEntry(sensor, param, self.dim, int(np.size(value)))
        self.entries.append(e)
        self.initial.extend(np.ravel(value).tolist())
        sig = np.ravel(np.asarray(sigma, dtype=float))
        self.prior_sigma.extend((np.full(e.size, sig[0]) if sig.size == 1 else sig).tolist())
        return e

    def find(self, sensor: str, param: str) -> CalibEntry | None:
        """Return a parameter's entry, or None when it is held fixed."""
        for e in self.entries:
            if e.sensor == sensor and e.param == param:
                return e
        return None


class PySensor(Protocol):
    """A sensor evaluated in bulk with numpy: rows per keyframe interval."""

    name: str
    kind: SensorKind

    def rows(self, rot: np.ndarray, pos: np.ndarray, cvec: np.ndarray) -> fx.IntervalRows:
        """Return whitened rows and Jacobians at poses (N,3,3), (N,3) and calibration c0."""
        ...


# ----------------------------------------------------------------------------- twist sensors


@dataclass
class TwistSensor:
    """An odometry-type sensor (ackermann, diff_drive, odometry) integrated per interval."""

    name: str
    kind: SensorKind
    t_s: np.ndarray
    z: tuple[np.ndarray, ...]
    names: tuple[str, ...]
    fixed: np.ndarray
    slots: list[CalibEntry | None]
    r_bs: np.ndarray
    t_bs: np.ndarray
    sigma: np.ndarray  # per reading: speed, lateral, vertical, yaw_rate
    pieces: fx.TwistPieces
    n_calib: int

    def params(self, cvec: np.ndarray) -> np.ndarray:
        """Return the model's parameters, estimated ones read from c0."""
        out = self.fixed.copy()
        for i, s in enumerate(self.slots):
            if s is not None:
                out[i] = cvec[s.start]
        return out

    def twist(self, cvec: np.ndarray) -> tuple[np.ndarray, ...]:
        """Return (v, ω, dv/dθ, dω/dθ) per reading at the current parameters."""
        th = self.params(cvec)
        if self.kind == SensorKind.ACKERMANN:
            return ackermann.twist(*self.z, *th)
        if self.kind == SensorKind.DIFF_DRIVE:
            return diff_drive.twist(*self.z, *th)
        return odometry.twist(*self.z, *th)

    def rows(self, rot: np.ndarray, pos: np.ndarray, cvec: np.ndarray) -> fx.IntervalRows:
        """Return whitened [x, y, z, yaw] rows per covered interval (see ``fx.twist_rows``)."""
        v, w, dv, dw = self.twist(cvec)
        delta, jd = fx.preintegrate_twist(self.pieces, v, w, dv, dw)
        jfull = np.zeros((len(delta), 3, self.n_calib))
        for i, s in enumerate(self.slots):
            if s is not None:
                jfull[:, :, s.start] = jd[:, :, i]
        return fx.twist_rows(rot, pos, self.r_bs, self.t_bs, self.pieces, delta, jfull,
                             self.sigma)


@dataclass
class MagSensor:
    """A magnetometer: z = M·R_Sᵀ·h + s per reading, R_S interpolated at the reading's time.

    Rows are grouped by keyframe interval (three per reading); M, s and h are read from c0
    where estimated, else the fixed values.
    """

    name: str
    kind: SensorKind
    t_s: np.ndarray
    z: np.ndarray
    interval: np.ndarray
    frac: np.ndarray
    r_bs: np.ndarray
    sigma: float
    unit: str
    fixed: dict[str, np.ndarray]
    slots: dict[str, CalibEntry | None]
    n_calib: int

    def params(self, cvec: np.ndarray) -> dict[str, np.ndarray]:
        """Return hard_iron (3), soft_iron (3, 3), field (3) at c0."""
        out = {}
        for name, val in self.fixed.items():
            e = self.slots.get(name)
            out[name] = cvec[e.start:e.start + e.size].reshape(val.shape) if e else val
        return out

    def predict(self, rot: np.ndarray, cvec: np.ndarray,
                sel: slice = slice(None)) -> tuple[np.ndarray, ...]:
        """Return (prediction, R(t), dε/dθ_k, dε/dθ_k+1, u = R_Sᵀh) per reading of ``sel``."""
        p = self.params(cvec)
        rt, d0, d1 = fx.interpolate_rotation(rot, self.interval[sel], self.frac[sel])
        u = np.einsum("ji,nkj,k->ni", self.r_bs, rt, p["field"])
        return u @ p["soft_iron"].T + p["hard_iron"], rt, d0, d1, u

    def error(self, rot: np.ndarray, cvec: np.ndarray, chunk: int = 20000) -> float:
        """Return ½·Σ of the squared whitened errors (in chunks: no large temporaries)."""
        total = 0.0
        for a in range(0, len(self.z), chunk):
            sel = slice(a, a + chunk)
            e = (self.predict(rot, cvec, sel)[0] - self.z[sel]) / self.sigma
            total += 0.5 * float(np.sum(e * e))
        return total

    def readings_in(self, lo: int, hi: int) -> slice:
        """Return the slice of readings whose interval is in [lo, hi)."""
        return slice(int(np.searchsorted(self.interval, lo)),
                     int(np.searchsorted(self.interval, hi)))

    def rows(self, rot: np.ndarray, pos: np.ndarray, cvec: np.ndarray,
             sel: slice = slice(None)) -> fx.IntervalRows:
        """Return whitened rows (3 per reading of ``sel``) with Jacobians on the poses and c0."""
        p = self.params(cvec)
        pred, rt, d0, d1, u = self.predict(rot, cvec, sel)
        w = 1.0 / self.sigma
        e = (pred - self.z[sel]) * w
        n = len(e)
        rth = np.einsum("nji,j->ni", rt, p["field"])
        dde = (p["soft_iron"] @ self.r_bs.T) @ geo.hat(rth) * w
        jx0 = np.zeros((n, 3, 6))
        jx1 = np.zeros((n, 3, 6))
        jx0[:, :, :3] = dde @ d0
        jx1[:, :, :3] = dde @ d1
        jc = np.zeros((n, 3, self.n_calib))
        if self.slots.get("hard_iron"):
            st = self.slots["hard_iron"].start
            jc[:, :, st:st + 3] = np.eye(3) * w
        if self.slots.get("soft_iron"):
            st = self.slots["soft_iron"].start
            for a in range(3):
                jc[:, a, st + 3 * a:st + 3 * a + 3] = u * w
        if self.slots.get("field"):
            st = self.slots["field"].start
            rs = rt @ self.r_bs
            jc[:, :, st:st + 3] = p["soft_iron"] @ np.swapaxes(rs, 1, 2) * w
        return fx.IntervalRows(self.interval[sel], e, jx0, jx1, jc)


def _twist_inputs(data: SensorData, cfg: SensorConfig) -> tuple[np.ndarray, ...]:
    """Return the reading columns a twist model takes."""
    if cfg.kind == SensorKind.ACKERMANN:
        cols = ("speed", "steer")
    elif cfg.kind == SensorKind.DIFF_DRIVE:
        cols = ("wheel_left", "wheel_right")
    else:
        cols = ("vx", "wz")
    vals = data.values(*cols)
    return tuple(vals[:, i] for i in range(vals.shape[1]))


# ----------------------------------------------------------------------------- inputs


@dataclass
class GnssInput:
    """One GNSS sensor's fixes in ENU at the datum, with sigmas (m)."""

    name: str
    t_s: np.ndarray
    enu: np.ndarray
    sigma: np.ndarray
    robust: str
    robust_k: float
    lever_arm: np.ndarray
    estimate: bool


@dataclass
class ImuInput:
    """The IMU's samples and placement (rotation possibly corrected by the gravity check)."""

    name: str
    t_s: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    r_bs: np.ndarray
    t_bs: np.ndarray
    noise: dict[str, float]
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    estimate: tuple[str, ...]
    gyro_scale: np.ndarray = field(default_factory=lambda: np.ones(3))


@dataclass
class Inputs:
    """Everything the graph needs from the stream and config, in solver units and times.

    Times are float seconds since ``t0_ns`` (keeps microsecond precision at epoch scale).
    """

    t0_ns: int
    datum: Datum
    t_key: np.ndarray
    imu: ImuInput
    gnss: list[GnssInput]
    poses: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, SensorConfig]]
    twist: list[tuple[SensorData, SensorConfig]]
    notes: list[str] = field(default_factory=list)
    mags: list[tuple[SensorData, SensorConfig]] = field(default_factory=list)


def gnss_enu(data: SensorData, datum: Datum) -> np.ndarray:
    """Return fixes as ENU metres at the datum (lat/lon/alt converted, x/y/z kept)."""
    if data.has("x", "y", "z"):
        return data.values("x", "y", "z")
    lat, lon, alt = (data.values("lat", "lon", "alt")[:, i] for i in range(3))
    return geo.geodetic_to_enu(lat, lon, alt, (datum.lat, datum.lon, datum.alt))


def _gnss_sigma(data: SensorData, cfg: SensorConfig) -> np.ndarray:
    """Return per-fix ENU sigmas: the message covariance, or the config's noise."""
    noise = {**SPECS[SensorKind.GNSS].noise_defaults, **cfg.noise}
    n = len(data)
    sig = np.tile([noise["position"], noise["position"], noise["vertical"]], (n, 1))
    if data.has("var_e", "var_n", "var_u"):
        var = data.values("var_e", "var_n", "var_u")
        ok = np.isfinite(var) & (var > 0)
        sig = np.where(ok, np.sqrt(np.where(ok, var, 1.0)), sig)
    return sig


def keyframe_times(fix_times: list[np.ndarray], t_start: float, t_end: float,
                   rate: float) -> np.ndarray:
    """Return keyframe times: every fix, filled so no gap exceeds 1/rate.

    Fixes closer than a tenth of the keyframe period share one keyframe, and the span's ends
    are added only when no fix lies near them: very short intervals make the IMU factor's
    information matrix ill-conditioned.
    """
    near = 0.1 / rate
    ts = np.concatenate(fix_times) if fix_times else np.zeros(0)
    ts = np.unique(ts[(ts >= t_start) & (ts <= t_end)])
    if len(ts):
        ts = ts[np.r_[True, np.diff(ts) > near]]
    if not len(ts) or ts[0] - t_start > 0.5 / rate:
        ts = np.r_[t_start, ts]
    if t_end - ts[-1] > 0.5 / rate:
        ts = np.r_[ts, t_end]
    gaps = np.diff(ts)
    nfill = np.maximum(np.ceil(gaps * rate - 1e-6).astype(int) - 1, 0)
    out = [ts[-1:]]
    for m in np.unique(nfill):
        sel = np.flatnonzero(nfill == m)
        frac = np.arange(m + 1) / (m + 1)
        out.append((ts[sel, None] + gaps[sel, None] * frac[None, :]).ravel())
    return np.unique(np.concatenate(out))


def _sensor(stream: MeasurementStream, name: str, cfg: SensorConfig) -> SensorData:
    """Return the stream's data for a configured sensor (SolveError when absent or empty)."""
    if name not in stream or len(stream[name]) == 0:
        raise SolveError(f"sensor {name!r} ({cfg.kind.value}, {cfg.source_label}) has no "
                         f"usable readings in the log: check its topic/file in the config")
    return stream[name]


def prepare(stream: MeasurementStream, config: Config) -> Inputs:
    """Check the log can be solved and collect the graph's inputs (SolveError if it cannot)."""
    cfgs = config.sensors
    imus = [n for n, c in cfgs.items() if c.kind == SensorKind.IMU]
    gnss_names = [n for n, c in cfgs.items() if c.kind == SensorKind.GNSS]
    pose_names = [n for n, c in cfgs.items() if c.kind == SensorKind.POSE]
    twist_names = [n for n, c in cfgs.items() if c.kind in TWIST_KINDS]
    if not gnss_names and not pose_names:
        raise SolveError("the config has no GNSS or pose sensor: the vehicle graph needs a "
                         "position source (an IMU+magnetometer log calibrates attitude-only)")
    if not imus:
        raise SolveError("the config has no IMU: the vehicle graph needs one between keyframes")
    if len(imus) > 1:
        raise SolveError(f"the config has {len(imus)} IMUs ({', '.join(imus)}); "
                         f"the vehicle graph uses one: remove the others")
    imu_data = _sensor(stream, imus[0], cfgs[imus[0]])
    t0 = int(imu_data.t_ns[0])

    def rel(d: SensorData) -> np.ndarray:
        return (d.t_ns - t0).astype(np.float64) * 1e-9

    notes: list[str] = []
    gnss_data = []
    for n in gnss_names:
        d = stream.get(n)
        if d is None or len(d) == 0:
            raise SolveError(f"GNSS sensor {n!r} ({cfgs[n].source_label}) has no fixes left "
                             f"(all dropped or missing): nothing anchors the trajectory")
        gnss_data.append(d)
    datum = config.datum
    if datum is None:
        if gnss_data and gnss_data[0].has("lat", "lon", "alt"):
            la, lo, al = gnss_data[0].values("lat", "lon", "alt")[0]
            datum = Datum(float(la), float(lo), float(al))
        else:
            datum = Datum(0.0, 0.0, 0.0)
    t_imu = rel(imu_data)
    span = t_imu[-1] - t_imu[0]
    if span < 10.0:
        raise SolveError(f"the IMU {imus[0]!r} covers only {span:.1f} s: a calibration needs "
                         f"at least 10 s of driving (a few minutes is better)")
    gins = []
    for d in gnss_data:
        c = cfgs[d.name]
        noise = {**SPECS[SensorKind.GNSS].noise_defaults, **c.noise}
        enu = gnss_enu(d, datum)
        ok = np.all(np.isfinite(enu), axis=1)
        ts = rel(d)[ok]
        inside = (ts >= t_imu[0]) & (ts <= t_imu[-1])
        if np.count_nonzero(inside) < 5:
            raise SolveError(f"GNSS sensor {d.name!r} has {np.count_nonzero(inside)} fixes within "
                             f"the IMU's time span: check that both come from the same run")
        gins.append(GnssInput(
            d.name, ts[inside], enu[ok][inside], _gnss_sigma(d, c)[ok][inside], c.robust,
            float(noise["robust_k"]), np.asarray(c.param("lever_arm"), float),
            "lever_arm" in c.estimate))
    poses = []
    for n in pose_names:
        d = _sensor(stream, n, cfgs[n])
        c = cfgs[n]
        noise = {**SPECS[SensorKind.POSE].noise_defaults, **c.noise}
        vals = d.values("x", "y", "z", "qw", "qx", "qy", "qz")
        sig = np.tile([noise["rotation"]] * 3 + [noise["position"]] * 3, (len(d), 1))
        if d.has("var_roll", "var_pitch", "var_yaw", "var_x", "var_y", "var_z"):
            var = d.values("var_roll", "var_pitch", "var_yaw", "var_x", "var_y", "var_z")
            ok = np.isfinite(var) & (var > 0)
            sig = np.where(ok, np.sqrt(np.where(ok, var, 1.0)), sig)
        ts = rel(d)
        inside = (ts >= t_imu[0]) & (ts <= t_imu[-1]) & np.all(np.isfinite(vals), axis=1)
        poses.append((n, ts[inside], vals[inside], sig[inside], c))
    twist = [(_sensor(stream, n, cfgs[n]), cfgs[n]) for n in twist_names]
    mags = [(_sensor(stream, n, c), c) for n, c in cfgs.items()
            if c.kind == SensorKind.MAGNETOMETER]
    fix_t = [g.t_s for g in gins]
    for _, ts, *_ in poses:
        fix_t.append(_decimate(ts, config.keyframe_rate))
    t_key = keyframe_times(fix_t, float(t_imu[0]), float(t_imu[-1]), config.keyframe_rate)
    ic = cfgs[imus[0]]
    inoise = {**SPECS[SensorKind.IMU].noise_defaults, **ic.noise}
    gyro = imu_data.values("gyro_x", "gyro_y", "gyro_z")
    accel = imu_data.values("accel_x", "accel_y", "accel_z")
    okr = np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1)
    r_bs = geo.rpy_to_matrix(np.asarray(ic.param("rotation_rpy"), float))
    # The graph works on scaled rates (scale ∘ reading), so its bias is scale ∘ gyro_bias.
    scale = np.asarray(ic.param("gyro_scale"), float)
    if "gyro_scale" in ic.estimate:
        notes.append(f"IMU {imus[0]}: gyro_scale is estimated only by the attitude-only graph "
                     f"(logs without a position source); held at {scale.tolist()} here")
    iin = ImuInput(imus[0], t_imu[okr], gyro[okr] * scale, accel[okr], r_bs,
                   np.asarray(ic.position, float), inoise,
                   scale * np.asarray(ic.param("gyro_bias"), float),
                   np.asarray(ic.param("accel_bias"), float),
                   tuple(e for e in ic.estimate if e != "gyro_scale"), scale)
    return Inputs(t0, datum, t_key, iin, gins, poses, twist, notes, mags)


def _decimate(ts: np.ndarray, rate: float) -> np.ndarray:
    """Return the first stamp in each 1/rate cell (pose sources faster than the keyframes)."""
    if len(ts) == 0:
        return ts
    cells = np.floor((ts - ts[0]) * rate).astype(np.int64)
    _, first = np.unique(cells, return_index=True)
    return ts[first]


# ----------------------------------------------------------------------------- the graph


@dataclass
class VehicleGraph:
    """The built problem: C++ factors, Python-side sensors, keys, initial values."""

    inputs: Inputs
    nonlinear: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    layout: CalibLayout
    py_sensors: list[TwistSensor]
    gnss_keyframes: list[np.ndarray]
    lever_keys: dict[str, int]
    pim: list[gtsam.PreintegratedCombinedMeasurements]
    ordering: gtsam.Ordering

    @property
    def n_keyframes(self) -> int:
        """Number of keyframes."""
        return len(self.inputs.t_key)


def _mag_initial(inp: Inputs, data: SensorData, c: SensorConfig, rot: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Return a magnetometer's readings in the keyframe span, initial s, M, h and priors.

    An all-zero configured field is initialised from the data: the mean of R(t)·R_bs·M⁻¹(z − s)
    over the readings, with the initial attitude (and then estimated, never held fixed).
    """
    t_key = inp.t_key
    t_s = (data.t_ns - inp.t0_ns).astype(np.float64) * 1e-9
    z = data.values("mag_x", "mag_y", "mag_z")
    ok = np.all(np.isfinite(z), axis=1) & (t_s >= t_key[0]) & (t_s < t_key[-1])
    t_s, z = t_s[ok], z[ok]
    if len(z) < 10:
        raise SolveError(f"magnetometer {c.name!r} ({c.source_label}) has {len(z)} finite "
                         f"readings within the IMU's time span: check its topic or drop it")
    init = {"hard_iron": np.asarray(c.param("hard_iron"), float).reshape(3),
            "soft_iron": np.asarray(c.param("soft_iron"), float).reshape(3, 3),
            "field": np.asarray(c.param("field"), float).reshape(3)}
    if not np.any(init["field"]):
        k = np.clip(np.searchsorted(t_key, t_s, side="right") - 1, 0, len(t_key) - 2)
        frac = (t_s - t_key[k]) / (t_key[k + 1] - t_key[k])
        rt, _, _ = fx.interpolate_rotation(rot, k, frac)
        r_bs = geo.rpy_to_matrix(np.asarray(c.rotation_rpy, float))
        local = np.linalg.solve(init["soft_iron"], (z - init["hard_iron"]).T).T
        init["field"] = np.einsum("nij,jk,nk->ni", rt, r_bs, local).mean(axis=0)
    prior = magnetometer.prior_sigmas(float(np.linalg.norm(init["field"])))
    prior["soft_iron"] = prior["soft_iron"].reshape(9)
    return t_s, z, init, prior


def block_ordering(n: int, block: int = 200, skip: int | None = None) -> list[int]:
    """Return the keyframe keys in a two-level nested-dissection order (calibration not included).

    Each block of ``block`` keyframes is eliminated in time order, then the block boundaries.
    A plain time order makes GTSAM's elimination tree one long chain, whose cost grew faster
    than linearly (30 min: 2.0 s per solve vs 0.7 s with blocks). ``skip`` leaves out B(skip).
    """
    inner: list[int] = []
    bounds: list[int] = []
    for s in range(0, n, block):
        e = min(n, s + block)
        last = e if e == n else e - 1
        for k in range(s, last):
            inner.extend((X(k), V(k)) if k == skip else (X(k), V(k), B(k)))
        if e < n:
            bounds.append(e - 1)
    for k in bounds:
        inner.extend((X(k), V(k)) if k == skip else (X(k), V(k), B(k)))
    return inner


def key_index(t_key: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Return the keyframe index of each time that is a keyframe time (within 2 ms)."""
    i = np.clip(np.searchsorted(t_key, t), 1, len(t_key) - 1)
    i = np.where(np.abs(t_key[i - 1] - t) < np.abs(t_key[i] - t), i - 1, i)
    return i


def build(inp: Inputs, config: Config, rot: np.ndarray, pos: np.ndarray, vel: np.ndarray,
          gyro_bias: np.ndarray, accel_bias: np.ndarray) -> VehicleGraph:
    """Build the graph and initial values from an initial trajectory at the keyframes."""
    t_key = inp.t_key
    n = len(t_key)
    g = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(n):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(rot[k]), pos[k]))
        values.insert(V(k), vel[k])
    bias0 = gtsam.imuBias.ConstantBias(accel_bias, gyro_bias)
    for k in range(n):
        values.insert(B(k), bias0)
    # IMU
    im = inp.imu
    params = imu.preintegration_params(im.noise, im.r_bs, im.t_bs)
    pims = imu.preintegrate(im.t_s, im.gyro, im.accel, t_key, params, bias0)
    for k, pim in enumerate(pims):
        g.add(gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim))
    spec = SPECS[SensorKind.IMU]
    sig_a = np.asarray(spec.param("accel_bias").prior_sigma, float)
    sig_g = np.asarray(spec.param("gyro_bias").prior_sigma, float)
    if "accel_bias" not in im.estimate:
        sig_a = sig_a * 1e-4
    if "gyro_bias" not in im.estimate:
        sig_g = sig_g * 1e-4
    prior0 = gtsam.imuBias.ConstantBias(im.accel_bias, im.gyro_bias)
    g.add(gtsam.PriorFactorConstantBias(B(0), prior0, gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[sig_a, sig_g])))
    # GNSS
    lever_keys: dict[str, int] = {}
    gkf = []
    for i, gi in enumerate(inp.gnss):
        kidx = key_index(t_key, gi.t_s)
        gkf.append(kidx)
        lk = None
        if gi.estimate:
            lk = lever_key(i)
            lever_keys[gi.name] = lk
            values.insert(lk, gi.lever_arm)
            sig = np.asarray(SPECS[SensorKind.GNSS].param("lever_arm").prior_sigma, float)
            g.add(gtsam.PriorFactorPoint3(lk, gi.lever_arm, gtsam.noiseModel.Diagonal.Sigmas(sig)))
        gnss.add_factors(g, [X(int(k)) for k in kidx], gi.enu, gi.sigma, gi.robust, gi.robust_k,
                         lk, gi.lever_arm)
    for _name, ts, vals, sig, c in inp.poses:
        kidx = key_index(t_key, ts)
        near = np.abs(t_key[kidx] - ts) < 2e-3
        t_bs = gtsam.Pose3(gtsam.Rot3(geo.rpy_to_matrix(np.asarray(c.rotation_rpy))),
                           np.asarray(c.position, float))
        pose.add_factors(g, [X(int(k)) for k in kidx[near]], vals[near], sig[near], t_bs)
    # odometry-type sensors: calibration vector layout first, then the sensors
    layout = CalibLayout()
    for _data, c in inp.twist:
        spec = SPECS[c.kind]
        for p in spec.params:
            if p.name in c.estimate:
                layout.add(c.name, p.name, np.asarray(c.param(p.name), float),
                           np.asarray(p.prior_sigma, float))
    mag_init = [_mag_initial(inp, data, c, rot) for data, c in inp.mags]
    for (_data, c), (_t, _z, init, prior) in zip(inp.mags, mag_init, strict=True):
        if c.field_unset and c.field_note() not in inp.notes:
            inp.notes.append(c.field_note())
        for name in ("hard_iron", "soft_iron", "field"):
            if name in c.effective_estimate:
                layout.add(c.name, name, init[name], prior[name])
    py: list[TwistSensor | MagSensor] = []
    for data, c in inp.twist:
        spec = SPECS[c.kind]
        noise = {**spec.noise_defaults, **c.noise}
        t_s = (data.t_ns - inp.t0_ns).astype(np.float64) * 1e-9
        z = _twist_inputs(data, c)
        ok = np.all(np.isfinite(np.column_stack(z)), axis=1)
        py.append(TwistSensor(
            name=c.name, kind=c.kind, t_s=t_s[ok], z=tuple(a[ok] for a in z),
            names=spec.param_names,
            fixed=np.array([float(c.param(p)) for p in spec.param_names]),
            slots=[layout.find(c.name, p) for p in spec.param_names],
            r_bs=geo.rpy_to_matrix(np.asarray(c.rotation_rpy, float)),
            t_bs=np.asarray(c.position, float),
            sigma=np.array([noise["speed"], noise["lateral"], noise["vertical"],
                            noise["yaw_rate"]]),
            pieces=fx.twist_pieces(t_s[ok], t_key), n_calib=layout.dim))
    for (data, c), (t_s, z, init, _prior) in zip(inp.mags, mag_init, strict=True):
        k = np.clip(np.searchsorted(t_key, t_s, side="right") - 1, 0, n - 2)
        unit = data.units.get("mag", c.units.get("mag", "T"))
        py.append(MagSensor(
            name=c.name, kind=c.kind, t_s=t_s, z=z, interval=k,
            frac=(t_s - t_key[k]) / (t_key[k + 1] - t_key[k]),
            r_bs=geo.rpy_to_matrix(np.asarray(c.rotation_rpy, float)),
            sigma=magnetometer.default_sigma(unit, c.noise.get("mag")), unit=unit, fixed=init,
            slots={nm: layout.find(c.name, nm) for nm in init}, n_calib=layout.dim))
    if layout.dim:
        c0 = np.asarray(layout.initial)
        values.insert(C_KEY, c0)
        g.add(gtsam.PriorFactorVector(C_KEY, c0, gtsam.noiseModel.Diagonal.Sigmas(
            np.asarray(layout.prior_sigma))))
    keys = block_ordering(n)
    keys.extend(lever_keys.values())
    if layout.dim:
        keys.append(C_KEY)
    return VehicleGraph(inp, g, values, layout, py, gkf, lever_keys, pims, gtsam.Ordering(keys))
