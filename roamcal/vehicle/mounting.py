"""The estimated IMU mounting: released after a first solve, preintegration renewed at it.

With ``rotation_rpy`` estimated the mounting is a graph node M (:mod:`roamcal.models.imu`).
From a rough initial trajectory a free M can trade with the keyframe attitudes (on a log whose
fixes are poor, the first steps turned it by 100°), so the first solve holds it at the pre-solve
alignment and :func:`release` then frees it, warm. The preintegrated deltas follow M exactly,
but the lever-arm compensation of an IMU away from the base origin was made at the rotation R0
the graph was built at: its error is |M·R0ᵀ| times the lever-arm acceleration (0.05 rad ×
0.3 m/s² of centripetal term on a 1 m lever: 0.015 m/s²), so the graph is rebuilt at the solved
M and re-solved warm until M stays within :data:`SETTLE_RAD` of R0; the fixed point is the
exact solution. An IMU at the origin needs no such round. The prior on M stays centred on the
pre-solve alignment through every rebuild.

A free M can also run off along a tilt the log's sensors do not pin: with a twist odometer (no
roll or pitch rates) and a free yaw_rate_scale, turning the base frame 90° about its x axis
trades the lateral and vertical pseudo-measurements and drops the yaw rate, and on the real
Husky log (skid steering slips sideways) that lowers the cost by a third. When the tilt moves
more than :data:`RUNOFF_RAD`, the solve is redone with the tilt held at the gravity alignment
(:data:`TILT_HOLD_RAD`) and only the heading about the base's up axis free, and a note says so.

:func:`profile_round` re-solves with the rotation *held* at nearby values: a profile-likelihood
check of the graph's own marginal, not part of a calibration.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B

from roamcal import geometry as geo
from roamcal.kinds import SensorKind
from roamcal.models import SPECS
from roamcal.vehicle.graph import C_KEY, VehicleGraph, build, poses_of
from roamcal.vehicle.inputs import Inputs
from roamcal.vehicle.lm import LMResult, levenberg_marquardt

Progress = Callable[[str, float], None]
#: Rebuild while the solved mounting is farther than this from the preintegration's rotation.
SETTLE_RAD = math.radians(0.05)
SETTLE_ROUNDS = 3
SETTLE_ITERATIONS = 10  # LM iterations of each warm re-solve at the renewed rotation
#: A tilt (about the base's x or y axis) moved farther than this from the alignment ran off.
RUNOFF_RAD = 0.3
TILT_HOLD_RAD = 1e-3  # prior sigma about base x and y when only the heading is estimated
#: Profile re-solves at the rotation ± this about each base axis.
MOUNT_STEP = math.radians(0.5)
PROFILE_ITERATIONS = 2  # LM iterations of each warm re-solve while profiling


def held(inp: Inputs) -> Inputs:
    """Return the inputs with the IMU rotation held at its current value (not a graph node)."""
    im = inp.imu
    return replace(inp, imu=replace(im, estimate=tuple(e for e in im.estimate
                                                       if e != "rotation_rpy")))


def resolve(vg: VehicleGraph, values: gtsam.Values, r_bs: np.ndarray, iterations: int = 6, *,
            mounting: bool | None = None) -> tuple[VehicleGraph, LMResult]:
    """Rebuild the graph at another IMU rotation and re-solve, warm-started from ``values``.

    ``mounting``: make the rotation a node starting at ``r_bs`` (True) or hold it there (False);
    None keeps the graph's choice. The node's prior keeps its centre.
    """
    im = vg.inputs.imu
    est = tuple(e for e in im.estimate if e != "rotation_rpy")
    if mounting or (mounting is None and vg.imu.mounting_key is not None):
        est = (*est, "rotation_rpy")
    inp = replace(vg.inputs, imu=replace(
        im, r_bs=r_bs, estimate=est, r_prior=im.r_bs if im.r_prior is None else im.r_prior))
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


def release(vg: VehicleGraph, res: LMResult, progress: Progress | None = None
            ) -> tuple[VehicleGraph, LMResult, str]:
    """Free the held IMU rotation of a solved graph; return the graph and solve, and a note.

    The returned graph is preintegrated at the solved mounting (see the module docstring).
    """
    im = vg.inputs.imu
    prior = im.r_bs if im.r_prior is None else im.r_prior
    held_vg, held_res = vg, res
    vg, res = resolve(vg, res.values, im.r_bs, SETTLE_ITERATIONS, mounting=True)
    tilt = np.degrees(geo.so3_log(vg.imu.mounting(res.values) @ prior.T))
    runoff = ""
    if np.linalg.norm(tilt[:2]) > math.degrees(RUNOFF_RAD):
        spec = float(np.max(SPECS[SensorKind.IMU].param("rotation_rpy").prior_sigma))
        heading_only = replace(held_vg.inputs.imu, r_prior_sigma=(TILT_HOLD_RAD,) * 2 + (spec,))
        vg, res = resolve(replace(held_vg, inputs=replace(held_vg.inputs, imu=heading_only)),
                          held_res.values, im.r_bs, SETTLE_ITERATIONS, mounting=True)
        runoff = (f"; free, its tilt ran off by {np.round(tilt, 1).tolist()} deg (base axes: "
                  f"a direction this log's sensors do not pin, so the fit traded it for their "
                  f"misfit), so the tilt is held at the gravity alignment (sigma "
                  f"{math.degrees(TILT_HOLD_RAD):.2f} deg) and only the heading is estimated")
    rounds = 0
    while np.any(im.t_bs) and rounds < SETTLE_ROUNDS:
        m = vg.imu.mounting(res.values)
        if np.linalg.norm(geo.so3_log(m @ vg.inputs.imu.r_bs.T)) <= SETTLE_RAD:
            break
        vg, res = resolve(vg, res.values, m, SETTLE_ITERATIONS)
        rounds += 1
        if progress:
            progress("mounting", rounds / SETTLE_ROUNDS)
    m = vg.imu.mounting(res.values)
    moved = np.degrees(geo.so3_log(m @ prior.T))
    again = (f"; the lever-arm compensation renewed at the solved rotation {rounds} time"
             f"{'s' if rounds != 1 else ''}" if rounds else "")
    sigma = float(np.max(SPECS[SensorKind.IMU].param("rotation_rpy").prior_sigma))
    note = (f"IMU {im.name}: rotation_rpy estimated in the graph (a Rot3 node, prior sigma "
            f"{math.degrees(sigma):.1f} deg about the pre-solve alignment): moved "
            f"{np.round(moved, 3).tolist()} deg (base axes) from it{runoff}{again}")
    return vg, res, note


def profile_round(vg: VehicleGraph, res: LMResult, progress: Progress | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Return a step and per-axis sigma from re-solves with the rotation held at ±MOUNT_STEP.

    One parabola per axis (cost = ½χ², so sigma = 1/√curvature): the profile likelihood,
    conditional on the other two axes, so never above the graph's marginal sigma.
    """
    r0 = vg.imu.mounting(res.values)
    c0 = resolve(vg, res.values, r0, iterations=PROFILE_ITERATIONS,
                 mounting=False)[1].final_error
    h = MOUNT_STEP
    step, sigma = np.zeros(3), np.full(3, np.inf)
    for i in range(3):
        costs = []
        for sgn in (-1.0, 1.0):
            d = np.zeros(3)
            d[i] = sgn * h
            costs.append(resolve(vg, res.values, geo.so3_exp(d) @ r0,
                                 iterations=PROFILE_ITERATIONS, mounting=False)[1].final_error)
            if progress:
                progress("mounting", (2 * i + (sgn > 0) + 1) / 6)
        curv = (costs[0] + costs[1] - 2.0 * c0) / h ** 2
        if curv > 0:
            sigma[i] = 1.0 / math.sqrt(curv)
            step[i] = float(np.clip(-(costs[1] - costs[0]) / (2 * h) / curv, -4 * h, 4 * h))
    return step, sigma
