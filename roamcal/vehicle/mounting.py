"""Refine the IMU rotation by profiling the solved cost over small rotations of it.

The rotation is a fixed input of the IMU preintegration, so it cannot be a graph node; instead
the graph is rebuilt and re-solved (warm) at six nearby rotations per round and a parabola per
axis gives the step and, from its curvature, the sigma (profile likelihood: the rest of the
graph is re-optimised at each point; the sigma is conditional on the other two axes).
Directions the drive does not constrain (roll, for a vehicle that stays level) come out flat:
large sigma, and the observability note says so.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B

from roamcal import geometry as geo
from roamcal.vehicle.graph import C_KEY, VehicleGraph, build, poses_of
from roamcal.vehicle.lm import LMResult, levenberg_marquardt

Progress = Callable[[str, float], None]
#: Re-solves at the rotation ± this about each base axis.
MOUNT_STEP = math.radians(0.5)
PROFILE_ITERATIONS = 2  # LM iterations of each warm re-solve while profiling
MAX_PROFILE_KEYFRAMES = 15000  # about 25 min at 10 Hz: seven extra solves stay affordable


def resolve(vg: VehicleGraph, values: gtsam.Values, r_bs: np.ndarray,
            iterations: int = 6) -> tuple[VehicleGraph, LMResult]:
    """Rebuild the graph with another IMU rotation and re-solve, warm-started from ``values``."""
    inp = vg.inputs.with_imu_rotation(r_bs)
    rot, pos = poses_of(values)
    vel = gtsam.utilities.extractVectors(values, "v")
    series = np.array([values.atConstantBias(B(k)).vector() for k in range(vg.n_keyframes)])
    mean = series.mean(axis=0)
    new = build(inp, rot, pos, vel, gyro_bias=mean[3:], accel_bias=mean[:3])
    for k in range(new.n_keyframes):
        new.values.update(B(k), gtsam.imuBias.ConstantBias(series[k, :3], series[k, 3:]))
    for key in vg.lever_keys.values():
        new.values.update(key, values.atPoint3(key))
    if vg.layout.dim:
        new.values.update(C_KEY, values.atVector(C_KEY))
    return new, levenberg_marquardt(new, iterations, 1e-6)


def profile_round(vg: VehicleGraph, res: LMResult, progress: Progress | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Return a step and per-axis sigma from re-solves at ±MOUNT_STEP about each base axis.

    One parabola per axis (cost = ½χ², so sigma = 1/√curvature): cross terms are left out
    because along weakly observed axes they drown in the inner solves' tolerance.
    """
    r0 = vg.inputs.imu.r_bs
    c0 = resolve(vg, res.values, r0, iterations=PROFILE_ITERATIONS)[1].final_error
    h = MOUNT_STEP
    step, sigma = np.zeros(3), np.full(3, np.inf)
    for i in range(3):
        costs = []
        for sgn in (-1.0, 1.0):
            d = np.zeros(3)
            d[i] = sgn * h
            costs.append(resolve(vg, res.values, geo.so3_exp(d) @ r0,
                                 iterations=PROFILE_ITERATIONS)[1].final_error)
            if progress:
                progress("mounting", (2 * i + (sgn > 0) + 1) / 6)
        curv = (costs[0] + costs[1] - 2.0 * c0) / h ** 2
        if curv > 0:
            sigma[i] = 1.0 / math.sqrt(curv)
            step[i] = float(np.clip(-(costs[1] - costs[0]) / (2 * h) / curv, -4 * h, 4 * h))
    return step, sigma


def refine_mounting(vg: VehicleGraph, res: LMResult, progress: Progress | None = None,
                    rounds: int = 2) -> tuple[VehicleGraph, LMResult, np.ndarray, str]:
    """Return the graph and solve at the refined rotation, its per-axis sigma and a note.

    A round is kept only when it lowers the cost; a second round runs only when a
    well-observed axis moved more than the probe step.
    """
    total = np.zeros(3)
    sigma = np.full(3, np.inf)
    for _ in range(rounds):
        step, sig = profile_round(vg, res, progress)
        vg1, res1 = resolve(vg, res.values, geo.so3_exp(step) @ vg.inputs.imu.r_bs,
                            iterations=20)
        if res1.final_error > res.final_error:
            sigma = sig
            break
        vg, res, sigma = vg1, res1, sig
        total += step
        if not np.any((np.abs(step) > MOUNT_STEP) & (sig < MOUNT_STEP)):
            break
    note = (f"IMU {vg.inputs.imu.name}: rotation_rpy refined by profiling the graph's cost over "
            f"small rotations of it (the preintegration needs it fixed, so it is not a graph "
            f"node): moved {np.degrees(total).round(2).tolist()} deg, sigma "
            f"{np.degrees(np.minimum(sigma, 1.0)).round(3).tolist()} deg")
    return vg, res, sigma, note
