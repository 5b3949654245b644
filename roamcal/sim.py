"""Simulate a car-like drive with known ground truth and known calibration (``roamcal simulate``).

The vehicle is an Ackermann car (base frame FLU at the rear-axle midpoint) driving a smooth path
with turns both ways, speed changes, stops and hills. The path is built so that every sensor
model roamcal uses holds exactly (up to the configured noise):

* Horizontal speed ``vh(t)`` (standing still for ``still_s`` seconds at the start, then 2–8 m/s
  with smooth stops) is integrated on a 1 kHz grid into horizontal arc length ``s``; the heading
  ``ψ(s)`` is an analytic function of ``s``; ``x, y`` integrate ``vh·(cos ψ, sin ψ)``; the height
  is an analytic terrain ``h(x, y)`` plus a constant axle height.
* Body x is the unit tangent of the path on the terrain and body z the terrain normal, so the
  world velocity is exactly along body x (no side or vertical slip: the non-holonomic model holds).
* Angular velocity, angular acceleration and linear acceleration come from 5-point finite
  differences on the 1 kHz grid (errors well below 1e-8 in SI units).

Sensors (names, topics and message types match the generated config):

* ``imu`` (/imu/data, sensor_msgs/msg/Imu) 100 Hz: gyro = R_BSᵀ·ω_B + b_g(t) + noise,
  accel = R_WSᵀ·(a_IMU − g_W) + b_a(t) + noise with g_W = [0, 0, −G0]; a_IMU includes
  α×r + ω×(ω×r) for an IMU at r ≠ 0 (default: the seed ATV's, 0.96 m ahead of the rear axle
  and 0.90 m above it, mounted upside down and turned 90°);
  biases are constant plus a random walk; truth.yaml holds their time mean.
* ``gnss`` (/gnss/fix, sensor_msgs/msg/NavSatFix) 5 Hz: antenna p + R·lever_arm to lat/lon/alt
  around the datum (pymap3d), white noise σ horizontal and 1.5σ vertical, covariance given;
  optionally an outage window and a few gross outliers (jumps of ``gnss_outlier_m``).
* ``mag`` (/imu/mag, sensor_msgs/msg/MagneticField, tesla) 50 Hz: M·R_WSᵀ·h + s + noise.
* ``wheels`` (/quadrivio/odometry, quadrivio/msg/QuadOdometry) 50 Hz: raw
  speed = v/k_speed, steer = (atan(ω_z·L/v) − steer_offset)/k_steer (at v ≈ 0 the steering angle
  of the path's planar curvature), plus noise.
* ``diff`` (/joint_states, sensor_msgs/msg/JointState, optional) 50 Hz: wheel rates
  ω_l = (v − ω_z·T/2)/r_l, ω_r = (v + ω_z·T/2)/r_r, plus noise.

``gnss_lag_s`` and ``wheel_lag_s`` make the GNSS and wheel (Ackermann, diff-drive) stamps late:
a reading stamped t is the truth at t − lag, so truth.yaml's ``time_offset`` of those sensors is
the lag (0.1 s and 0.03 s by default); config.yaml estimates ``time_offset`` (as every starter
config does), starting from 0.

The defaults look like a real vehicle, not like the model's assumptions: the IMU away from the
axle and turned, late stamps, long hills plus short bumps that pitch and roll the vehicle, 5 Hz
GNSS, and sensors that start and stop apart (``late_start_s``, ``early_stop_s``: the GNSS gets
its first fix 1.2 s after the IMU starts and loses it 0.7 s before the IMU stops). Tests that need
the ideal case say so (``imu_position=(0, 0, 0)``, lags 0, ``bump_scale=0`` …).

All noise comes from numpy Generators seeded from ``seed`` (one child stream per sensor), so the
same options give the same values to the bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from roamcal import __version__, units
from roamcal import geometry as geo
from roamcal.config import default_estimate, parse_config
from roamcal.errors import RoamcalError
from roamcal.fsutil import atomic_write_text
from roamcal.io.writer import StaticTransform
from roamcal.report.tum import write_tum
from roamcal.stream import MeasurementStream, SensorData, SensorKind, Source
from roamcal.units import G0

DT_S = 1e-3  # fine grid step
_PAD = 8  # fine-grid samples before t=0 and after the end (finite-difference stencils)
_D1 = np.array([1.0, -8.0, 0.0, 8.0, -1.0]) / 12.0  # 5-point first derivative (times 1/dt)
_D2 = np.array([-1.0, 16.0, -30.0, 16.0, -1.0]) / 12.0  # 5-point second derivative (1/dt^2)
_OFFSETS = np.arange(-2, 3)

QUAD_ODOMETRY = "quadrivio/msg/QuadOdometry"

# Terrain: sum of plane waves (amplitude m, kx rad/m, ky rad/m, phase rad); slopes up to ~10°.
_TERRAIN = (
    (1.6, 2 * math.pi / 150.0, 0.0, 0.4),
    (1.3, 0.0, 2 * math.pi / 120.0, 1.3),
    (0.7, 2 * math.pi / 110.0, 2 * math.pi / 95.0, 2.1),
)
# Bumps: the same form, short wavelengths; they pitch and roll the vehicle by a few degrees at
# 0.3-1 Hz, as rough ground does (without them a drive barely shows roll).
_BUMPS = (
    (0.12, 2 * math.pi / 19.0, 2 * math.pi / 31.0, 0.7),
    (0.08, -2 * math.pi / 23.0, 2 * math.pi / 13.0, 2.3),
    (0.05, 2 * math.pi / 11.0, -2 * math.pi / 17.0, 4.1),
)
# Heading as a function of horizontal arc length: ψ0 + ε·s − A1·cos(k1·s) − A2·sin(k2·s + φ2).
_PSI0, _EPS = 0.6, 2 * math.pi / 4000.0
_A1, _K1 = 2.4, 2 * math.pi / 300.0
_A2, _K2, _PHI2 = 0.6, 2 * math.pi / 80.0, 0.5


class SimError(RoamcalError):
    """The simulation options are not usable (bad window, duration, rate)."""


@dataclass(frozen=True)
class SimOptions:
    """Everything that defines a simulated drive: length, seed, sensors, truth and noise."""

    duration_s: float = 120.0
    seed: int = 0
    diff_drive: bool = False
    gnss_outage_s: tuple[float, float] | None = None  # seconds from the start, no fixes
    gnss_sigma_m: float = 0.3  # horizontal; vertical is 1.5x
    gnss_outliers: int = 0  # this many fixes (after the standing start) jump far away
    gnss_outlier_m: float = 1000.0  # size of each jump, metres, random horizontal direction
    # stamps late against the IMU clock by this much (s): a reading stamped t was taken at t − lag
    gnss_lag_s: float = 0.1
    wheel_lag_s: float = 0.03  # the Ackermann and diff-drive readings
    # sensors start and stop apart: (sensor, seconds after the IMU's first sample) and
    # (sensor, seconds before the IMU's last sample); the IMU spans the whole drive
    late_start_s: tuple[tuple[str, float], ...] = (("gnss", 1.2), ("mag", 0.4), ("wheels", 0.25),
                                                   ("diff", 0.25))
    early_stop_s: tuple[tuple[str, float], ...] = (("gnss", 0.7), ("mag", 0.9), ("wheels", 0.15),
                                                   ("diff", 0.15))
    # motion
    still_s: float = 5.0  # standing still at the start (gravity / bias initialisation)
    stop_every_s: float = 150.0  # a smooth stop this often (0: never)
    stop_s: float = 3.0  # standing time of each stop
    terrain_scale: float = 1.0  # 0 = flat ground
    bump_scale: float = 1.0  # short bumps (10-25 m) that pitch and roll the vehicle; 0 = none
    axle_height_m: float = 0.3
    start_time_ns: int = 1_700_000_000 * 10**9
    # rates, Hz (periods must be whole milliseconds)
    imu_rate_hz: float = 100.0
    gnss_rate_hz: float = 5.0
    mag_rate_hz: float = 50.0
    wheels_rate_hz: float = 50.0
    diff_rate_hz: float = 50.0
    truth_rate_hz: float = 100.0  # trajectory rows (a divisor of the IMU rate)
    # config produced
    truth_init: bool = False  # config params equal the truth instead of init_error off
    init_error: float = 0.10  # relative error of the config's initial params
    noiseless: bool = False  # no sensor noise and no bias random walk (tests)
    # true placement and calibration
    datum: tuple[float, float, float] = (45.47, 9.23, 120.0)
    # the placements of the seed's ATV (ROAMFREE's Quadrivio): IMU ahead of and above the rear
    # axle, mounted upside down and turned 90° (x to the left); antenna beside it
    imu_position: tuple[float, float, float] = (0.96, -0.03, 0.90)
    imu_rotation_rpy: tuple[float, float, float] = (math.pi, 0.0, math.pi / 2)
    mag_rotation_rpy: tuple[float, float, float] | None = None  # None: the IMU's (one chip)
    gyro_bias: tuple[float, float, float] = (0.004, -0.003, 0.002)
    accel_bias: tuple[float, float, float] = (0.05, -0.08, 0.03)
    lever_arm: tuple[float, float, float] = (0.70, -0.46, 0.88)
    mag_field_t: tuple[float, float, float] = (0.0, 22e-6, -40e-6)
    hard_iron_t: tuple[float, float, float] = (3.0e-6, -2.0e-6, 1.5e-6)
    soft_iron: tuple[tuple[float, float, float], ...] = (
        (1.02, 0.03, -0.02), (0.03, 0.97, 0.04), (-0.02, 0.04, 1.01))
    k_speed: float = 0.0584
    k_steer: float = -0.5622
    steer_offset: float = -0.006
    wheelbase: float = 1.25
    wheel_radius_left: float = 0.165
    wheel_radius_right: float = 0.167
    track_width: float = 0.55
    # noise
    gyro_noise: float = 2.0e-4  # rad/s/sqrt(Hz)
    accel_noise: float = 2.0e-3  # m/s^2/sqrt(Hz)
    gyro_bias_walk: float = 1.0e-6  # rad/s^2/sqrt(Hz)
    accel_bias_walk: float = 1.0e-5  # m/s^3/sqrt(Hz)
    mag_noise_t: float = 1.0e-7  # T per sample
    speed_noise: float = 0.02  # m/s per sample (of v, before dividing by k_speed)
    steer_noise: float = 0.002  # rad per sample (of the steering angle)
    wheel_rate_noise: float = 0.02  # rad/s per sample
    # an absolute pose source (a localisation such as amcl, mocap or SLAM output), written as
    # geometry_msgs/PoseWithCovarianceStamped on /amcl_pose with its covariance; 0 Hz: none
    pose_rate_hz: float = 0.0
    pose_sigma_m: float = 0.05  # per axis
    pose_sigma_rad: float = 0.02  # per axis (roll, pitch, yaw)
    pose_position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # its frame in the base frame
    pose_yaw_rad: float = 0.0  # its frame's yaw in the base frame
    # sensors left out of the log (and the config): any of "imu", "gnss", "mag", "wheels"
    # (e.g. a differential-drive robot with odometry and poses: diff_drive=True,
    # pose_rate_hz=5, leave_out=("imu", "gnss", "mag", "wheels"))
    leave_out: tuple[str, ...] = ()

    @property
    def mag_rpy(self) -> tuple[float, float, float]:
        """The magnetometer's mounting: its own, or the IMU's when it shares the chip."""
        rpy = self.imu_rotation_rpy if self.mag_rotation_rpy is None else self.mag_rotation_rpy
        return (float(rpy[0]), float(rpy[1]), float(rpy[2]))

    def __post_init__(self) -> None:
        if not self.duration_s > self.still_s + 1.0:
            raise SimError(f"--duration must exceed the {self.still_s:g} s standing start "
                           f"by at least 1 s, got {self.duration_s:g}")
        if self.gnss_sigma_m < 0:
            raise SimError(f"--gnss-sigma must be >= 0 m, got {self.gnss_sigma_m:g}")
        for name in ("imu", "gnss", "mag", "wheels", "diff"):
            _period_ms(getattr(self, f"{name}_rate_hz"), name)
        if self.pose_rate_hz:
            _period_ms(self.pose_rate_hz, "pose")
        bad = [n for n in self.leave_out if n not in ("imu", "gnss", "mag", "wheels")]
        if bad:
            raise SimError(f"leave_out: {', '.join(map(repr, bad))} is not a sensor that can be "
                           f"left out (imu, gnss, mag, wheels)")
        if self.imu_rate_hz % self.truth_rate_hz > 1e-9:
            raise SimError(f"truth rate {self.truth_rate_hz:g} Hz must divide the IMU rate "
                           f"{self.imu_rate_hz:g} Hz")
        for lag in ("gnss_lag_s", "wheel_lag_s"):
            if not abs(getattr(self, lag)) < 0.5 * self.duration_s:
                raise SimError(f"--{lag[:-2].replace('_', '-')} must be a finite number of "
                               f"seconds well within the drive, got {getattr(self, lag)}")
        for label, spans in (("late_start_s", self.late_start_s),
                             ("early_stop_s", self.early_stop_s)):
            for name, sec in spans:
                bad_time = not 0 <= sec < 0.25 * self.duration_s
                if name not in _OFFSETS_MS or name == "imu" or bad_time:
                    raise SimError(f"{label}: ({name!r}, {sec}) must name a sensor other than the "
                                   f"IMU and a time in [0, duration/4)")
        if self.gnss_outage_s is not None:
            t0, t1 = self.gnss_outage_s
            if not 0 <= t0 < t1:
                raise SimError(f"--gnss-outage must be T0:T1 with 0 <= T0 < T1, got {t0}:{t1}")


@dataclass
class SimResult:
    """A simulated drive: the measurements, the truth trajectory, the calibration, a config."""

    stream: MeasurementStream
    truth: pd.DataFrame  # t_ns x y z qw qx qy qz vx vy vz wx wy wz bg_* ba_*
    calibration: dict[str, Any]  # calibration.yaml schema
    config: dict[str, Any]  # roamcal config schema (topic sources)
    options: SimOptions = field(default_factory=SimOptions)


def parse_window(text: str) -> tuple[float, float]:
    """Parse ``T0:T1`` (seconds from the start) into a (t0, t1) pair."""
    try:
        return units.parse_window(text)
    except ValueError as err:
        if str(err) == "format":
            raise SimError(f"--gnss-outage: expected T0:T1 in seconds, e.g. 60:90, got {text!r}"
                           ) from None
        raise SimError(f"--gnss-outage: expected 0 <= T0 < T1, got {text!r}") from None


def _period_ms(rate_hz: float, name: str) -> int:
    """Return a sensor's period in whole fine-grid steps (SimError if it is not whole)."""
    if not rate_hz > 0:
        raise SimError(f"{name} rate must be positive, got {rate_hz:g} Hz")
    steps = 1.0 / (rate_hz * DT_S)
    if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
        raise SimError(f"{name} rate {rate_hz:g} Hz: the period must be a whole number of ms")
    return round(steps)


# ---------------------------------------------------------------- geometry helpers


def _smoothstep(u: np.ndarray) -> np.ndarray:
    """Quintic 0→1 ramp on [0, 1] with zero first and second derivatives at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)


def terrain(x: np.ndarray, y: np.ndarray, scale: float = 1.0, bumps: float = 0.0
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return terrain height h and its gradient (h_x, h_y) at world (x, y), metres.

    ``scale`` scales the long hills (slopes up to ~10°), ``bumps`` the short bumps.
    """
    h = np.zeros_like(x)
    hx = np.zeros_like(x)
    hy = np.zeros_like(x)
    waves = [(scale * amp, *rest) for amp, *rest in _TERRAIN] \
        + [(bumps * amp, *rest) for amp, *rest in _BUMPS]
    for a, kx, ky, phase in waves:
        if a == 0.0:
            continue
        arg = kx * x + ky * y + phase
        h += a * np.sin(arg)
        c = a * np.cos(arg)
        hx += c * kx
        hy += c * ky
    return h, hx, hy


def heading(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the planar heading ψ(s) and curvature dψ/ds at horizontal arc length s."""
    psi = _PSI0 + _EPS * s - _A1 * np.cos(_K1 * s) - _A2 * np.sin(_K2 * s + _PHI2)
    kappa = _EPS + _A1 * _K1 * np.sin(_K1 * s) - _A2 * _K2 * np.cos(_K2 * s + _PHI2)
    return psi, kappa


def speed_profile(tau: np.ndarray, opts: SimOptions) -> np.ndarray:
    """Return the horizontal speed (m/s) at times tau (s from the start): still, ramp, stops."""
    cruise = 5.0 + 2.0 * np.sin(2 * np.pi * tau / 47.0 + 0.3) \
        + 0.8 * np.sin(2 * np.pi * tau / 113.0 + 1.1)
    v = cruise * _smoothstep((tau - opts.still_s) / 4.0)
    if opts.stop_every_s > 0:
        ramp = 4.0
        k = 1
        while True:
            centre = opts.still_s + k * opts.stop_every_s
            a = centre - opts.stop_s / 2 - ramp
            if a > tau[-1]:
                break
            b = centre + opts.stop_s / 2
            dip = _smoothstep((tau - a) / ramp) * (1.0 - _smoothstep((tau - b) / ramp))
            v = v * (1.0 - dip)
            k += 1
    return v


# ---------------------------------------------------------------- the path


@dataclass(frozen=True)
class _Path:
    """The drive on the 1 kHz grid: index i is time (i − _PAD)·DT_S from the start."""

    vh: np.ndarray
    s: np.ndarray
    psi: np.ndarray
    x: np.ndarray
    y: np.ndarray
    opts: SimOptions

    @property
    def n_grid(self) -> int:
        return len(self.vh)


def _build_path(opts: SimOptions) -> _Path:
    """Integrate speed and heading on the fine grid into a planar path."""
    n = round(opts.duration_s / DT_S) + 2 * _PAD + 1
    tau = (np.arange(n) - _PAD) * DT_S
    vh = speed_profile(tau, opts)
    s = _cumtrapz(vh)
    psi, _ = heading(s)
    x = _cumtrapz(vh * np.cos(psi))
    y = _cumtrapz(vh * np.sin(psi))
    return _Path(vh=vh, s=s, psi=psi, x=x - x[_PAD], y=y - y[_PAD], opts=opts)


def _cumtrapz(f: np.ndarray) -> np.ndarray:
    """Cumulative trapezoid integral on the fine grid, starting at 0."""
    out = np.empty_like(f)
    out[0] = 0.0
    np.cumsum((f[1:] + f[:-1]) * (0.5 * DT_S), out=out[1:])
    return out


def _frame(path: _Path, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return position (…, 3), body-to-world rotation (…, 3, 3) and world velocity at grid idx."""
    x, y, psi, vh = path.x[idx], path.y[idx], path.psi[idx], path.vh[idx]
    h, hx, hy = terrain(x, y, path.opts.terrain_scale, path.opts.bump_scale)
    c, s = np.cos(psi), np.sin(psi)
    slope = hx * c + hy * s
    tangent = np.stack([c, s, slope], axis=-1) / np.sqrt(1.0 + slope**2)[..., None]
    normal = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    left = np.cross(normal, tangent)
    rot = np.stack([tangent, left, normal], axis=-1)
    pos = np.stack([x, y, h + path.opts.axle_height_m], axis=-1)
    vel = vh[..., None] * np.stack([c, s, slope], axis=-1)
    return pos, rot, vel


@dataclass(frozen=True)
class _Kin:
    """Kinematics of the base frame at a set of grid indices (world ENU, body FLU)."""

    pos: np.ndarray  # (n, 3) world
    rot: np.ndarray  # (n, 3, 3) body to world
    vel: np.ndarray  # (n, 3) world
    acc: np.ndarray  # (n, 3) world
    omega: np.ndarray  # (n, 3) body
    alpha: np.ndarray  # (n, 3) body
    speed: np.ndarray  # (n,) |v|, along body x
    kappa: np.ndarray  # (n,) planar path curvature (steering at standstill)


def _kinematics(path: _Path, idx: np.ndarray, chunk: int = 100_000) -> _Kin:
    """Evaluate the base-frame kinematics at grid indices with 5-point finite differences."""
    parts: list[_Kin] = []
    for lo in range(0, max(len(idx), 1), chunk):
        sub = idx[lo:lo + chunk]
        stencil = sub[:, None] + _OFFSETS[None, :]
        pos, rot, vel = _frame(path, stencil)
        r0 = rot[:, 2]
        rdot = np.einsum("k,nkij->nij", _D1, rot) / DT_S
        rddot = np.einsum("k,nkij->nij", _D2, rot) / DT_S**2
        r0t = np.transpose(r0, (0, 2, 1))
        omega = geo.vee(r0t @ rdot)
        alpha = geo.vee(r0t @ rddot)
        acc = np.einsum("k,nki->ni", _D1, vel) / DT_S
        _, kappa = heading(path.s[sub])
        parts.append(_Kin(pos=pos[:, 2], rot=r0, vel=vel[:, 2], acc=acc, omega=omega,
                          alpha=alpha, speed=np.linalg.norm(vel[:, 2], axis=1), kappa=kappa))
    names = _Kin.__dataclass_fields__
    return _Kin(*(np.concatenate([getattr(p, f) for p in parts]) for f in names))


def _sample_idx(path: _Path, rate_hz: float, offset_ms: int, name: str) -> np.ndarray:
    """Grid indices of a sensor's samples: every period from offset_ms (after the sensor's
    late start), up to its early stop, within the duration."""
    period = _period_ms(rate_hz, name)
    opts = path.opts
    start = round(dict(opts.late_start_s).get(name, 0.0) / DT_S)
    stop = round(dict(opts.early_stop_s).get(name, 0.0) / DT_S)
    last = path.n_grid - 1 - _PAD - stop
    first = _PAD + offset_ms + start
    first += (-(first - _PAD - offset_ms)) % period  # stay on the sensor's own sample grid
    return np.arange(first, last, period, dtype=np.int64)


def _stamps(path: _Path, idx: np.ndarray, lag_s: float = 0.0) -> np.ndarray:
    """Nanosecond stamps of grid indices, ``lag_s`` late."""
    return path.opts.start_time_ns + (idx - _PAD) * round(DT_S * 1e9) + round(lag_s * 1e9)


# ---------------------------------------------------------------- sensors


_OFFSETS_MS = {"imu": 0, "mag": 3, "wheels": 5, "diff": 7, "gnss": 37, "pose": 11}
_TOPICS = {"imu": "/imu/data", "gnss": "/gnss/fix", "mag": "/imu/mag",
           "wheels": "/quadrivio/odometry", "diff": "/joint_states", "pose": "/amcl_pose"}
_MSGTYPES = {"imu": "sensor_msgs/msg/Imu", "gnss": "sensor_msgs/msg/NavSatFix",
             "mag": "sensor_msgs/msg/MagneticField", "wheels": QUAD_ODOMETRY,
             "diff": "sensor_msgs/msg/JointState",
             "pose": "geometry_msgs/msg/PoseWithCovarianceStamped"}
FRAME_IDS = {"imu": "imu_link", "gnss": "gnss_link", "mag": "imu_link", "wheels": "base_link",
             "diff": "base_link", "pose": "map"}
BASE_FRAME = "base_link"


def frame_ids(opts: SimOptions) -> dict[str, str]:
    """Header frame ids: FRAME_IDS, with the magnetometer in its own frame if it is turned
    relative to the IMU."""
    if opts.mag_rpy == tuple(float(a) for a in opts.imu_rotation_rpy):
        return dict(FRAME_IDS)
    return {**FRAME_IDS, "mag": "mag_link"}


def static_transforms(opts: SimOptions) -> list[StaticTransform]:
    """The true sensor mountings as /tf_static transforms from base_link to each sensor frame.

    The magnetometer shares the IMU's position (its model has none); the GNSS antenna frame is
    at the lever arm, not turned.
    """
    out = [StaticTransform(BASE_FRAME, FRAME_IDS["imu"], tuple(opts.imu_position),
                           tuple(opts.imu_rotation_rpy)),
           StaticTransform(BASE_FRAME, FRAME_IDS["gnss"], tuple(opts.lever_arm))]
    mag_frame = frame_ids(opts)["mag"]
    if mag_frame != FRAME_IDS["imu"]:
        out.append(StaticTransform(BASE_FRAME, mag_frame, tuple(opts.imu_position),
                                   opts.mag_rpy))
    return out
_SOURCE_FILE = "<simulated>"


def _source(name: str) -> Source:
    return Source(file=_SOURCE_FILE, topic=_TOPICS[name], msgtype=_MSGTYPES[name])


def _random_walk(rng: np.random.Generator, n: int, density: float, dt: float,
                 start: np.ndarray) -> np.ndarray:
    """Return n samples of a 3-axis random walk starting at ``start`` (density per sqrt(Hz))."""
    steps = rng.standard_normal((n, 3)) * (density * math.sqrt(dt))
    steps[0] = 0.0
    return start[None, :] + np.cumsum(steps, axis=0)


def _imu(path: _Path, rng: np.random.Generator, opts: SimOptions
         ) -> tuple[SensorData, _Kin, np.ndarray, np.ndarray, np.ndarray]:
    """Simulate the IMU; also return its kinematics, stamps and bias series for the truth."""
    idx = _sample_idx(path, opts.imu_rate_hz, _OFFSETS_MS["imu"], "imu")
    kin = _kinematics(path, idx)
    n = len(idx)
    dt = 1.0 / opts.imu_rate_hz
    walk = 0.0 if opts.noiseless else 1.0
    bg = _random_walk(rng, n, walk * opts.gyro_bias_walk, dt, np.asarray(opts.gyro_bias))
    ba = _random_walk(rng, n, walk * opts.accel_bias_walk, dt, np.asarray(opts.accel_bias))
    r_bs = geo.rpy_to_matrix(opts.imu_rotation_rpy)
    lever = np.asarray(opts.imu_position, dtype=float)
    w, al = kin.omega, kin.alpha
    lever_acc_b = np.cross(al, lever) + np.cross(w, np.cross(w, lever))
    acc_imu_w = kin.acc + np.einsum("nij,nj->ni", kin.rot, lever_acc_b)
    g_w = np.array([0.0, 0.0, -G0])
    f_b = np.einsum("nji,nj->ni", kin.rot, acc_imu_w - g_w)
    gyro = w @ r_bs + bg  # R_BSᵀ·ω for row vectors is ω·R_BS
    accel = f_b @ r_bs + ba
    sg = 0.0 if opts.noiseless else opts.gyro_noise / math.sqrt(dt)
    sa = 0.0 if opts.noiseless else opts.accel_noise / math.sqrt(dt)
    gyro = gyro + rng.standard_normal((n, 3)) * sg
    accel = accel + rng.standard_normal((n, 3)) * sa
    cols: dict[str, Any] = {"t_ns": _stamps(path, idx)}
    for k, ax in enumerate("xyz"):
        cols[f"gyro_{ax}"] = gyro[:, k]
    for k, ax in enumerate("xyz"):
        cols[f"accel_{ax}"] = accel[:, k]
    for ax in "xyz":
        cols[f"var_gyro_{ax}"] = np.full(n, max(sg, 1e-12) ** 2)
    for ax in "xyz":
        cols[f"var_accel_{ax}"] = np.full(n, max(sa, 1e-12) ** 2)
    data = SensorData("imu", SensorKind.IMU, pd.DataFrame(cols), _source("imu"))
    return data, kin, cols["t_ns"], bg, ba


def _gnss(path: _Path, rng: np.random.Generator, opts: SimOptions) -> SensorData:
    """Simulate GNSS fixes of the antenna at p + R·lever_arm, as lat/lon/alt with covariance."""
    idx = _sample_idx(path, opts.gnss_rate_hz, _OFFSETS_MS["gnss"], "gnss")
    kin = _kinematics(path, idx)
    ant = kin.pos + np.einsum("nij,j->ni", kin.rot, np.asarray(opts.lever_arm))
    sig = 0.0 if opts.noiseless else opts.gnss_sigma_m
    sigmas = np.array([sig, sig, 1.5 * sig])
    ant = ant + rng.standard_normal(ant.shape) * sigmas
    t_ns = _stamps(path, idx, opts.gnss_lag_s)
    if opts.gnss_outliers > 0:
        moving = np.flatnonzero((t_ns - opts.start_time_ns) * 1e-9 > opts.still_s)
        pick = np.sort(rng.choice(moving, size=min(opts.gnss_outliers, len(moving)),
                                  replace=False))
        angle = rng.uniform(0.0, 2 * np.pi, len(pick))
        ant[pick, 0] += opts.gnss_outlier_m * np.cos(angle)
        ant[pick, 1] += opts.gnss_outlier_m * np.sin(angle)
    if opts.gnss_outage_s is not None:
        t0, t1 = opts.gnss_outage_s
        tau = (t_ns - opts.start_time_ns) * 1e-9
        keep = ~((tau >= t0) & (tau <= t1))
        ant, t_ns = ant[keep], t_ns[keep]
    lat, lon, alt = geo.enu_to_geodetic(ant, opts.datum)
    n = len(t_ns)
    var = np.maximum(sigmas, 1e-3) ** 2
    table = pd.DataFrame({
        "t_ns": t_ns, "lat": np.asarray(lat, float), "lon": np.asarray(lon, float),
        "alt": np.asarray(alt, float), "status": np.zeros(n),
        "var_e": np.full(n, var[0]), "var_n": np.full(n, var[1]), "var_u": np.full(n, var[2]),
    })
    return SensorData("gnss", SensorKind.GNSS, table, _source("gnss"))


def _mag(path: _Path, rng: np.random.Generator, opts: SimOptions) -> SensorData:
    """Simulate the magnetometer: M·R_WSᵀ·h + s + noise, in tesla."""
    idx = _sample_idx(path, opts.mag_rate_hz, _OFFSETS_MS["mag"], "mag")
    _, rot, _ = _frame(path, idx)
    r_ws = rot @ geo.rpy_to_matrix(opts.mag_rpy)
    h_s = np.einsum("nji,j->ni", r_ws, np.asarray(opts.mag_field_t))
    z = h_s @ np.asarray(opts.soft_iron).T + np.asarray(opts.hard_iron_t)
    sig = 0.0 if opts.noiseless else opts.mag_noise_t
    z = z + rng.standard_normal(z.shape) * sig
    n = len(idx)
    var = max(sig, 1e-12) ** 2
    table = pd.DataFrame({"t_ns": _stamps(path, idx), "mag_x": z[:, 0], "mag_y": z[:, 1],
                          "mag_z": z[:, 2], "var_mag_x": np.full(n, var),
                          "var_mag_y": np.full(n, var), "var_mag_z": np.full(n, var)})
    return SensorData("mag", SensorKind.MAGNETOMETER, table, _source("mag"), units={"mag": "T"})


def _steer_angle(kin: _Kin, wheelbase: float) -> np.ndarray:
    """True steering angle: atan(ω_z·L/v) when moving, the path curvature's angle when still."""
    moving = kin.speed > 0.05
    kappa = np.where(moving, kin.omega[:, 2] / np.where(moving, kin.speed, 1.0), kin.kappa)
    return np.arctan(kappa * wheelbase)


def _wheels(path: _Path, rng: np.random.Generator, opts: SimOptions) -> SensorData:
    """Simulate raw Ackermann readings (PLC units): speed = v/k_speed, steer via k_steer, ψ."""
    idx = _sample_idx(path, opts.wheels_rate_hz, _OFFSETS_MS["wheels"], "wheels")
    kin = _kinematics(path, idx)
    n = len(idx)
    sv = 0.0 if opts.noiseless else opts.speed_noise
    sd = 0.0 if opts.noiseless else opts.steer_noise
    # encoders read exactly zero when the vehicle stands still
    v = np.where(kin.speed > 0.0, kin.speed + rng.standard_normal(n) * sv, 0.0)
    delta = _steer_angle(kin, opts.wheelbase) + rng.standard_normal(n) * sd
    table = pd.DataFrame({"t_ns": _stamps(path, idx, opts.wheel_lag_s),
                          "speed": v / opts.k_speed,
                          "steer": (delta - opts.steer_offset) / opts.k_steer})
    return SensorData("wheels", SensorKind.ACKERMANN, table, _source("wheels"))


def _diff(path: _Path, rng: np.random.Generator, opts: SimOptions) -> SensorData:
    """Simulate differential-drive wheel rates (rad/s) of wheels at ±track/2 on body y."""
    idx = _sample_idx(path, opts.diff_rate_hz, _OFFSETS_MS["diff"], "diff")
    kin = _kinematics(path, idx)
    n = len(idx)
    sw = 0.0 if opts.noiseless else opts.wheel_rate_noise
    half = 0.5 * opts.track_width * kin.omega[:, 2]
    wl = (kin.speed - half) / opts.wheel_radius_left + rng.standard_normal(n) * sw
    wr = (kin.speed + half) / opts.wheel_radius_right + rng.standard_normal(n) * sw
    table = pd.DataFrame({"t_ns": _stamps(path, idx, opts.wheel_lag_s), "wheel_left": wl,
                          "wheel_right": wr})
    return SensorData("diff", SensorKind.DIFF_DRIVE, table, _source("diff"))


def _pose(path: _Path, rng: np.random.Generator, opts: SimOptions) -> SensorData:
    """Simulate an absolute pose source: the pose of its frame (at ``pose_position``, turned
    by ``pose_yaw_rad`` in the base frame) in the world, with noise and its covariance."""
    idx = _sample_idx(path, opts.pose_rate_hz, _OFFSETS_MS["pose"], "pose")
    kin = _kinematics(path, idx)
    n = len(idx)
    sp = 0.0 if opts.noiseless else opts.pose_sigma_m
    sr = 0.0 if opts.noiseless else opts.pose_sigma_rad
    r_bs = geo.rpy_to_matrix(np.array([0.0, 0.0, opts.pose_yaw_rad]))
    pos = kin.pos + np.einsum("nij,j->ni", kin.rot, np.asarray(opts.pose_position, float))
    pos = pos + rng.standard_normal((n, 3)) * sp
    rot = kin.rot @ r_bs @ geo.so3_exp(rng.standard_normal((n, 3)) * sr)
    q = geo.matrix_to_quat(rot)
    vp, vr = max(opts.pose_sigma_m, 1e-3) ** 2, max(opts.pose_sigma_rad, 1e-4) ** 2
    table = pd.DataFrame({"t_ns": _stamps(path, idx), "x": pos[:, 0], "y": pos[:, 1],
                          "z": pos[:, 2], "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2],
                          "qz": q[:, 3], "var_x": vp, "var_y": vp, "var_z": vp,
                          "var_roll": vr, "var_pitch": vr, "var_yaw": vr})
    return SensorData("pose", SensorKind.POSE, table, _source("pose"))


# ---------------------------------------------------------------- truth and config


def _truth_table(kin: _Kin, t_ns: np.ndarray, bg: np.ndarray, ba: np.ndarray,
                 step: int) -> pd.DataFrame:
    """Trajectory rows (every ``step``-th IMU sample) with attitude, velocity, rates and biases."""
    sel = slice(None, None, step)
    q = geo.matrix_to_quat(kin.rot[sel])
    cols: dict[str, Any] = {"t_ns": t_ns[sel]}
    for k, ax in enumerate("xyz"):
        cols[ax] = kin.pos[sel, k]
    for k, c in enumerate(("qw", "qx", "qy", "qz")):
        cols[c] = q[:, k]
    for k, ax in enumerate("xyz"):
        cols[f"v{ax}"] = kin.vel[sel, k]
    for k, ax in enumerate("xyz"):
        cols[f"w{ax}"] = kin.omega[sel, k]
    for k, ax in enumerate("xyz"):
        cols[f"bg_{ax}"] = bg[sel, k]
    for k, ax in enumerate("xyz"):
        cols[f"ba_{ax}"] = ba[sel, k]
    return pd.DataFrame({k: (v if k == "t_ns" else v + 0.0) for k, v in cols.items()})  # no -0


def _entry(value: Any, unit: str) -> dict[str, Any]:
    """A calibration.yaml parameter entry with zero sigma (it is the truth)."""
    return {"value": np.asarray(value, dtype=float).tolist(), "sigma": 0.0, "unit": unit}


def _truth_params(opts: SimOptions, bg_mean: np.ndarray, ba_mean: np.ndarray
                  ) -> dict[str, dict[str, tuple[Any, str]]]:
    """The true value and unit of every calibration parameter, per sensor."""
    out: dict[str, dict[str, tuple[Any, str]]] = {
        "imu": {"gyro_bias": (bg_mean, "rad/s"), "accel_bias": (ba_mean, "m/s^2"),
                "rotation_rpy": (opts.imu_rotation_rpy, "rad")},
        "gnss": {"lever_arm": (opts.lever_arm, "m"), "time_offset": (opts.gnss_lag_s, "s")},
        "mag": {"hard_iron": (opts.hard_iron_t, "T"), "soft_iron": (opts.soft_iron, "1"),
                "field": (opts.mag_field_t, "T")},
        "wheels": {"k_speed": (opts.k_speed, "m/s per raw unit"),
                   "k_steer": (opts.k_steer, "rad per raw unit"),
                   "steer_offset": (opts.steer_offset, "rad"),
                   "wheelbase": (opts.wheelbase, "m"), "time_offset": (opts.wheel_lag_s, "s")},
    }
    for name in opts.leave_out:
        out.pop(name, None)
    if opts.pose_rate_hz:
        out["pose"] = {"lever_arm": (opts.pose_position, "m"),
                       "yaw_offset": (opts.pose_yaw_rad, "rad")}
    if opts.diff_drive:
        out["diff"] = {"wheel_radius_left": (opts.wheel_radius_left, "m"),
                       "wheel_radius_right": (opts.wheel_radius_right, "m"),
                       "track_width": (opts.track_width, "m"),
                       "time_offset": (opts.wheel_lag_s, "s")}
    return out


def _calibration(opts: SimOptions, params: dict[str, dict[str, tuple[Any, str]]],
                 n_per_sensor: dict[str, int]) -> dict[str, Any]:
    """The true calibration in the calibration.yaml schema, plus how it was simulated."""
    lat, lon, alt = opts.datum
    sim = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(opts).items()
           if not isinstance(v, tuple | list) or k == "gnss_outage_s"}
    sim["late_start_s"] = {k: float(v) for k, v in opts.late_start_s}
    sim["early_stop_s"] = {k: float(v) for k, v in opts.early_stop_s}
    return {
        "sensors": {name: {p: _entry(v, u) for p, (v, u) in ps.items()}
                    for name, ps in params.items()},
        "datum": {"lat": lat, "lon": lon, "alt": alt},
        "units": {"mag": "T"},
        "simulation": {"roamcal": __version__, **sim, "messages": n_per_sensor,
                       "note": "gyro_bias and accel_bias are the time means of the drifting "
                               "biases; truth.csv holds their series (bg_*, ba_*)"},
    }


def _offset(value: Any, rel: float, first: int = 0) -> list[Any]:
    """Return ``value`` with each element off by ±rel (alternating sign), as plain lists."""
    arr = np.asarray(value, dtype=float)
    signs = np.where((np.arange(arr.size) + first) % 2 == 0, 1.0, -1.0).reshape(arr.shape)
    return _round(arr * (1.0 + rel * signs))


def _round(arr: np.ndarray) -> Any:
    """Plain lists/floats rounded to 10 significant digits (readable YAML)."""
    return np.vectorize(lambda x: float(f"{x:.10g}"), otypes=[float])(arr).tolist()


_KINDS = {"imu": SensorKind.IMU, "gnss": SensorKind.GNSS, "mag": SensorKind.MAGNETOMETER,
          "wheels": SensorKind.ACKERMANN, "diff": SensorKind.DIFF_DRIVE, "pose": SensorKind.POSE}
#: Parameters the config gives their true value and holds fixed (the usual ones are estimated).
_KNOWN = {"mag": ("field",)}
#: The stamp lag option of each sensor that has one (time_offset: estimated when non-zero).
_LAGS = {"gnss": "gnss_lag_s", "wheels": "wheel_lag_s", "diff": "wheel_lag_s"}
_FIELDS = {"wheels": {"speed": "speed", "steer": "steer"},
           "diff": {"wheel_left": "velocity[0]", "wheel_right": "velocity[1]"}}


def _noise(opts: SimOptions) -> dict[str, dict[str, float]]:
    """Config noise entries matching the simulated noise (floored so none is zero)."""
    v_max = 9.0
    yaw_sigma = v_max * opts.steer_noise / opts.wheelbase
    r_mean = 0.5 * (opts.wheel_radius_left + opts.wheel_radius_right)
    return {
        "imu": {"gyro": opts.gyro_noise, "accel": opts.accel_noise,
                "gyro_bias_walk": opts.gyro_bias_walk, "accel_bias_walk": opts.accel_bias_walk},
        "gnss": {"position": round(max(opts.gnss_sigma_m, 0.01), 6),
                 "vertical": round(max(1.5 * opts.gnss_sigma_m, 0.015), 6)},
        "mag": {"mag": opts.mag_noise_t},
        "wheels": {"speed": opts.speed_noise, "yaw_rate": round(yaw_sigma, 4)},
        "diff": {"speed": round(max(r_mean * opts.wheel_rate_noise, 1e-3), 6),
                 "yaw_rate": round(max(2 * r_mean * opts.wheel_rate_noise / opts.track_width,
                                       1e-3), 6)},
        "pose": {"position": round(max(opts.pose_sigma_m, 1e-3), 6),
                 "rotation": round(max(opts.pose_sigma_rad, 1e-4), 6)},
    }


def build_config(opts: SimOptions, params: dict[str, dict[str, tuple[Any, str]]]
                 ) -> dict[str, Any]:
    """Return a ready config: topics, placements, noise, initial params off the truth."""
    rel = 0.0 if opts.truth_init else opts.init_error
    noise = _noise(opts)
    lat, lon, alt = opts.datum
    sensors: dict[str, Any] = {}
    for name, ps in params.items():
        entry: dict[str, Any] = {"kind": _KINDS[name].value, "topic": _TOPICS[name]}
        if name in _FIELDS:
            entry["fields"] = dict(_FIELDS[name])
        estimate = default_estimate(_KINDS[name], known=_KNOWN.get(name, ()))
        estimated = [p for p in ps if p in estimate]
        init = {p: _offset(ps[p][0], rel, first=k) for k, p in enumerate(estimated)}
        fixed = {p: np.asarray(v, float).tolist() for p, (v, _) in ps.items()
                 if p not in estimate and p not in ("rotation_rpy", "time_offset")}
        if "time_offset" in estimate:  # starts at 0: the lag is what is unknown
            init["time_offset"] = float(getattr(opts, _LAGS[name])) if opts.truth_init else 0.0
        if name == "imu":
            entry["position"] = list(opts.imu_position)
            entry["rotation_rpy"] = list(opts.imu_rotation_rpy)
        elif name == "gnss":
            entry["position"] = init["lever_arm"]
        elif name == "mag":
            entry["rotation_rpy"] = list(opts.mag_rpy)
        elif name == "pose":
            entry["position"] = list(opts.pose_position)
        entry["noise"] = noise[name]
        entry["params"] = {**init, **fixed}
        entry["estimate"] = list(estimate)
        sensors[name] = entry
    return {"datum": {"lat": lat, "lon": lon, "alt": alt}, "keyframe_rate": 10.0,
            "sensors": sensors}


# ---------------------------------------------------------------- entry points


def simulate(opts: SimOptions) -> SimResult:
    """Simulate a drive in memory: measurements, truth trajectory, true calibration, config."""
    path = _build_path(opts)
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(opts.seed).spawn(5)]
    imu, kin, t_ns, bg, ba = _imu(path, rngs[0], opts)
    stream = MeasurementStream()
    made = {"imu": lambda: imu, "gnss": lambda: _gnss(path, rngs[1], opts),
            "mag": lambda: _mag(path, rngs[2], opts),
            "wheels": lambda: _wheels(path, rngs[3], opts)}
    for name, make in made.items():
        data = make()  # every generator runs, so leaving a sensor out keeps the others' noise
        if name not in opts.leave_out:
            stream.add(data)
    if opts.diff_drive:
        stream.add(_diff(path, rngs[4], opts))
    if opts.pose_rate_hz:
        pose_rng = np.random.default_rng(np.random.SeedSequence(opts.seed).spawn(6)[5])
        stream.add(_pose(path, pose_rng, opts))
    step = round(opts.imu_rate_hz / opts.truth_rate_hz)
    truth = _truth_table(kin, t_ns, bg, ba, step)
    params = _truth_params(opts, bg.mean(axis=0), ba.mean(axis=0))
    counts = {name: len(data) for name, data in stream.items()}
    config = build_config(opts, params)
    parse_config(config, "<simulated config>")  # the generated config must always validate
    return SimResult(stream=stream, truth=truth, calibration=_calibration(opts, params, counts),
                     config=config, options=opts)


FORMATS = ("mcap", "ros1", "ros2", "csv")


def log_path(out_dir: Path, name: str, fmt: str) -> Path:
    """Where ``simulate_to_dir`` writes a format's log."""
    return {"mcap": out_dir / f"{name}.mcap", "ros1": out_dir / f"{name}.bag",
            "ros2": out_dir / f"{name}_ros2", "csv": out_dir / f"{name}_csv"}[fmt]


def _yaml(doc: dict[str, Any], header: str) -> str:
    """Dump a document as YAML with a comment header (deterministic)."""
    from roamcal.io.writer import dump_yaml

    return dump_yaml(doc, header)


def write_truth_csv(path: Path, truth: pd.DataFrame) -> None:
    """Write the truth trajectory as CSV (t_ns exact; floats with 10 significant digits)."""
    atomic_write_text(path, truth.to_csv(index=False, float_format="%.10g", lineterminator="\n"))


def simulate_to_dir(out_dir: str | Path, opts: SimOptions, formats: Sequence[str] = ("mcap",),
                    name: str = "drive") -> list[Path]:
    """Simulate a drive; write its log(s), truth.yaml, truth.csv, truth.tum and config.yaml.

    Logs: ``<name>.mcap``, ``<name>.bag``, ``<name>_ros2/`` (sqlite3) and ``<name>_csv/`` (one
    CSV per sensor plus its own config.yaml); bag/MCAP logs carry the true sensor mountings on
    ``/tf_static``. truth.tum is the true base-frame trajectory in TUM format (as roamcal's
    trajectory.tum). config.yaml reads the bag/MCAP logs by topic (or, when CSV is the only
    format, the CSV files). Every file is written atomically.
    """
    from roamcal.io import writer

    out = Path(out_dir)
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise SimError(f"unknown format(s) {', '.join(bad)}; expected {', '.join(FORMATS)}")
    if out.exists() and not out.is_dir():
        raise SimError(f"{out}: exists and is not a folder; give --out a folder")
    if not name or "/" in name or name.startswith("."):
        raise SimError(f"--name must be a plain file name, got {name!r}")
    result = simulate(opts)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    header = (f"made by roamcal {__version__} simulate: duration {opts.duration_s:g} s, "
              f"seed {opts.seed}")
    for fmt in dict.fromkeys(formats):
        target = log_path(out, name, fmt)
        if fmt == "csv":
            writer.write_csv_dir(target, result.stream, base_config=result.config, header=header)
        else:
            writer.write_log(target, result.stream, fmt, frame_ids=frame_ids(opts),
                             static_tf=static_transforms(opts))
        written.append(target)
    atomic_write_text(out / "truth.yaml", _yaml(result.calibration, "true calibration, " + header))
    write_truth_csv(out / "truth.csv", result.truth)
    write_tum(out / "truth.tum", result.truth)
    if set(formats) == {"csv"}:  # only CSV: the top-level config reads the CSV files too
        from roamcal.io.writer import csv_config

        top, what = csv_config(result.config, result.stream), f"the CSV files of {name}_csv/"
    else:
        top, what = result.config, "the bag/MCAP log(s) of this folder"
    atomic_write_text(out / "config.yaml", _yaml(top, f"config for {what}, {header}"))
    written += [out / "truth.yaml", out / "truth.csv", out / "truth.tum", out / "config.yaml"]
    return written
