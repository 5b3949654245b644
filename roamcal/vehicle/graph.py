"""Build the vehicle factor graph by asking each sensor object for its part.

The only place that assembles the vehicle's GTSAM graph. Keys: ``X(k)`` Pose3 (base frame in
ENU), ``V(k)`` world velocity, ``B(k)`` IMU bias at keyframe k (the IMU sensor's); ``c0`` one
Vector of every estimated odometry/magnetometer parameter (layout in
:class:`~roamcal.models.sensor.CalibLayout`); ``l<i>`` the lever arm of GNSS sensor i; ``m0`` the
IMU's mounting rotation (Rot3) when it is estimated.

C++ factors live in a NonlinearFactorGraph, their indices kept by sensor name and role
(:attr:`VehicleGraph.handles`). Odometry-type sensors and magnetometers give numpy rows instead,
re-linearised in bulk each iteration by :mod:`roamcal.vehicle.lm`. Keyframes sit at every
position fix plus evenly spaced fill (:func:`roamcal.vehicle.inputs.keyframe_times`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from roamcal.errors import SolveError
from roamcal.models import SENSORS, standstill
from roamcal.models.gnss import GnssSensor
from roamcal.models.imu import ImuSensor
from roamcal.models.planar import PlanarMotion, finite_velocity
from roamcal.models.sensor import CalibLayout, FactorSink, Frame, GraphState, Sensor
from roamcal.models.twist import TwistSensor
from roamcal.stream import SensorKind
from roamcal.vehicle.dead_reckoning import add_gauge_prior
from roamcal.vehicle.inputs import Inputs

C_KEY = gtsam.Symbol("c", 0).key()
#: handles[CALIBRATION][PRIOR]: the prior on c0 (the graph's own factor, no sensor's).
CALIBRATION = "c0"


def poses_of(values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """Return keyframe rotations (N,3,3) and positions (N,3) from the values."""
    a = gtsam.utilities.extractPose3(values)
    return a[:, :9].reshape(-1, 3, 3), a[:, 9:12].copy()


@dataclass
class VehicleGraph:
    """The built problem: C++ factors with their handles, the sensors, keys, initial values."""

    inputs: Inputs
    frame: Frame
    nonlinear: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    layout: CalibLayout
    imu: ImuSensor | PlanarMotion  # the motion model: PlanarMotion in a log without IMU
    sensors: list[Sensor]  # graph order: IMU, GNSS, pose, odometry, magnetometers
    handles: dict[str, dict[str, list[int]]]
    ordering: gtsam.Ordering

    @property
    def n_keyframes(self) -> int:
        """Number of keyframes."""
        return len(self.inputs.t_key)

    @property
    def gnss(self) -> list[GnssSensor]:
        """The GNSS sensors, in config order."""
        return [s for s in self.sensors if isinstance(s, GnssSensor)]

    @property
    def lever_keys(self) -> dict[str, int]:
        """GNSS sensor name → its lever arm's key, for the estimated ones."""
        return {s.name: s.lever_key for s in self.gnss if s.lever_key is not None}

    @property
    def notes(self) -> list[str]:
        """The inputs' notes, then the sensors' (each once)."""
        out = list(self.inputs.notes)
        for s in self.sensors:
            out.extend(n for n in s.notes() if n not in out)
        return out

    def cvec(self, values: gtsam.Values) -> np.ndarray:
        """Return the calibration vector c0 (empty when nothing numpy-side is estimated)."""
        return values.atVector(C_KEY) if self.layout.dim else np.zeros(0)

    @property
    def has_imu(self) -> bool:
        """True when an IMU links the keyframes (V and B nodes); False: the odometry does."""
        return not isinstance(self.imu, PlanarMotion)

    def velocities(self, values: gtsam.Values) -> np.ndarray:
        """Return keyframe world velocities: V(k), or (no IMU) the positions' differences."""
        if self.has_imu:
            return gtsam.utilities.extractVectors(values, "v")
        return finite_velocity(self.inputs.t_key, poses_of(values)[1])

    def state(self, values: gtsam.Values) -> GraphState:
        """Return the graph at these values, as the sensors read it."""
        rot, pos = poses_of(values)
        return GraphState(self.frame, values, self.nonlinear, self.handles, rot, pos,
                          self.velocities(values), self.cvec(values))

    def lacking(self, t: float) -> list[tuple[str, float, float]]:
        """Return (sensor, from, to) for each sensor with no reading within a second of t.

        The span is the sensor's gap around t (from/to in seconds into the log; the log's
        start or end where the sensor starts late or stops early).
        """
        inp = self.inputs
        t_lo, t_hi = float(inp.t_key[0]), float(inp.t_key[-1])
        times = [] if inp.imu is None else [(inp.imu.name, inp.imu.t_s)]
        times.extend((g.name, g.t_s) for g in inp.gnss)
        times.extend((p.config.name, p.t_s) for p in inp.poses)
        times.extend((r.config.name, (r.data.t_ns - inp.t0_ns).astype(np.float64) * 1e-9)
                     for r in inp.readings)
        out = []
        for name, ts in times:
            ts = np.sort(np.asarray(ts, float))
            i = int(np.searchsorted(ts, t))
            a = float(ts[i - 1]) if i > 0 else t_lo
            b = float(ts[i]) if i < len(ts) else t_hi
            if b - a > 2.0 and min(t - a, b - t) > -1.0:
                out.append((name, a, b))
        return out

    def explain(self, err: RuntimeError) -> SolveError:
        """Turn GTSAM's indeterminant-system error into a one-line explanation.

        Near a keyframe it names each sensor without readings around it, the span it lacks,
        and what to change.
        """
        m = re.search(r"Symbol: ([a-z])(\d+)", str(err))
        where = ""
        if m:
            sym, idx = m.group(1), int(m.group(2))
            if sym in "xvb" and idx < self.n_keyframes:
                t = float(self.inputs.t_key[idx])
                where = f" near keyframe {idx} (t = {t:.1f} s into the log)"
                gaps = self.lacking(t)
                if gaps:
                    spans = "; ".join(f"{n} has no readings from {a:.1f} s to {b:.1f} s"
                                      for n, a, b in gaps)
                    return SolveError(
                        f"the graph is degenerate{where}: {spans}; cut the log to the span "
                        f"the sensors cover (or fill the gap), or estimate fewer parameters "
                        f"of {', '.join(dict.fromkeys(n for n, _, _ in gaps))}")
            elif sym == "c":
                names = ", ".join(f"{e.sensor}.{e.param}" for e in self.layout.entries)
                where = f" in the calibration ({names})"
            elif sym == "l":
                where = " in a GNSS lever arm"
            elif sym == "m":
                where = " in the IMU mounting (rotation_rpy)"
        return SolveError(f"the graph is degenerate{where}: the log does not constrain it (a "
                          f"sensor gap, no motion, or a parameter nothing observes); estimate "
                          f"fewer parameters or use a longer drive")


def block_ordering(n: int, block: int = 200, skip: int | None = None, *,
                   imu: bool = True) -> list[int]:
    """Return the keyframe keys in a two-level nested-dissection order (calibration not included).

    Each block of ``block`` keyframes is eliminated in time order, then the block boundaries.
    A plain time order makes GTSAM's elimination tree one long chain, whose cost grew faster
    than linearly (30 min: 2.0 s per solve vs 0.7 s with blocks). ``skip`` leaves out B(skip);
    ``imu`` False: poses only (a graph without IMU has no V and B nodes).
    """
    def keys(k: int) -> tuple[int, ...]:
        if not imu:
            return (X(k),)
        return (X(k), V(k)) if k == skip else (X(k), V(k), B(k))

    inner: list[int] = []
    bounds: list[int] = []
    for s in range(0, n, block):
        e = min(n, s + block)
        last = e if e == n else e - 1
        for k in range(s, last):
            inner.extend(keys(k))
        if e < n:
            bounds.append(e - 1)
    for k in bounds:
        inner.extend(keys(k))
    return inner


def make_sensors(inp: Inputs, rot: np.ndarray, *, gyro_bias: np.ndarray,
                 accel_bias: np.ndarray, z0: float = 0.0
                 ) -> tuple[Frame, ImuSensor | PlanarMotion, list[Sensor]]:
    """Return the frame and every sensor object, in graph order (the motion model first).

    Without IMU the motion model is :class:`PlanarMotion` (z held near ``z0`` at the start).
    """
    imu: ImuSensor | PlanarMotion
    if inp.imu is None:
        frame = Frame(inp.t0_ns, inp.t_key, rot)
        odo = [SENSORS[r.config.kind].create(r.data, r.config, frame) for r in inp.twist]
        covered = np.zeros(len(inp.t_key) - 1, bool)
        for o in odo:
            covered |= o.pieces.covered
        imu = PlanarMotion.create(frame, z0, tuple(r.config.name for r in inp.twist), covered)
    else:
        rates = (inp.imu.gyro - gyro_bias) @ inp.imu.r_bs.T  # base frame
        frame = Frame(inp.t0_ns, inp.t_key, rot, inp.imu.t_s, rates)
        imu = SENSORS[SensorKind.IMU].create(inp.imu, frame, gyro_bias=gyro_bias,
                                             accel_bias=accel_bias)
    sensors: list[Sensor] = [imu]
    sensors.extend(SENSORS[SensorKind.GNSS].create(g, frame, index=i)
                   for i, g in enumerate(inp.gnss))
    sensors.extend(SENSORS[SensorKind.POSE].create(p, frame) for p in inp.poses)
    datum = (inp.datum.lat, inp.datum.lon, inp.datum.alt)  # magnetometers: the field model's
    sensors.extend(SENSORS[s.config.kind].create(s.data, s.config, frame, datum=datum)
                   if s.config.kind == SensorKind.MAGNETOMETER
                   else SENSORS[s.config.kind].create(s.data, s.config, frame)
                   for s in inp.readings)
    still = standstill.for_vehicle(inp.imu, [s for s in sensors if isinstance(s, TwistSensor)],
                                   inp.t_key)
    if still is not None:
        sensors.append(still)
    sensors.sort(key=lambda s: s.GROUP)
    return frame, imu, sensors


def build(inp: Inputs, rot: np.ndarray, pos: np.ndarray, vel: np.ndarray, *,
          gyro_bias: np.ndarray, accel_bias: np.ndarray) -> VehicleGraph:
    """Build the graph and initial values from an initial trajectory at the keyframes."""
    n = len(inp.t_key)
    frame, imu, sensors = make_sensors(inp, rot, gyro_bias=gyro_bias, accel_bias=accel_bias,
                                       z0=float(pos[0, 2]))
    g = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(n):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(rot[k]), pos[k]))
        if inp.imu is not None:
            values.insert(V(k), vel[k])
    sink = FactorSink(g)
    for s in sensors:
        s.add_factors(sink, values)
    if inp.dead_reckoned:
        add_gauge_prior(sink, rot[0], pos[0])
    layout = CalibLayout()
    for s in sensors:
        for param, value, sigma in s.calibration():
            layout.add(s.name, param, value, sigma)
    for s in sensors:
        s.bind(layout)
    if layout.dim:
        c0 = np.asarray(layout.initial)
        values.insert(C_KEY, c0)
        sink.to(CALIBRATION, "prior").add(gtsam.PriorFactorVector(
            C_KEY, c0, gtsam.noiseModel.Diagonal.Sigmas(np.asarray(layout.prior_sigma))))
    keys = block_ordering(n, imu=inp.imu is not None)
    keys.extend(s.lever_key for s in sensors
                if isinstance(s, GnssSensor) and s.lever_key is not None)
    if imu.mounting_key is not None:
        keys.append(imu.mounting_key)
    if layout.dim:
        keys.append(C_KEY)
    return VehicleGraph(inp, frame, g, values, layout, imu, sensors, sink.handles,
                        gtsam.Ordering(keys))
