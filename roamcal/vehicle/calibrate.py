"""Calibrate a log with a position source: prepare, guess, build, solve, mounting, assemble.

The orchestration only (as Kalibr's ``IccCalibrator``): every sensor-kind detail is in the
sensor objects of :mod:`roamcal.models`, every step in its own module of this package.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import gtsam
import numpy as np

from roamcal.config import Config
from roamcal.errors import SolveError
from roamcal.solution import Solution
from roamcal.stream import MeasurementStream
from roamcal.vehicle.assemble import Reporting, assemble
from roamcal.vehicle.graph import VehicleGraph, build
from roamcal.vehicle.initial import InitialGuess, start
from roamcal.vehicle.inputs import prepare
from roamcal.vehicle.lm import LMResult, levenberg_marquardt, row_error
from roamcal.vehicle.mounting import held, release

Progress = Callable[[str, float], None]
METHOD = "LevenbergMarquardt (hand-driven, explicit time ordering)"


def initial_graph(stream: MeasurementStream, config: Config, step: Progress, *,
                  hold_mounting: bool = False) -> tuple[VehicleGraph, InitialGuess]:
    """Prepare the inputs, check the IMU mounting, guess the start and build the graph.

    ``hold_mounting`` builds it with the IMU rotation held even when it is estimated (the
    guess's inputs still say it is).
    """
    step("prepare", 0.0)
    inp = prepare(stream, config)
    if inp.imu is None:  # the odometry links the keyframes
        from roamcal.vehicle.odometry_start import start as odometry_start

        guess = odometry_start(inp)
    else:
        guess = start(inp)
    step("build", 0.0)
    inp = held(guess.inputs) if hold_mounting and inp.imu is not None else guess.inputs
    vg = build(inp, guess.rot, guess.pos, guess.vel, gyro_bias=guess.gyro_bias,
               accel_bias=guess.accel_bias)
    return vg, guess


def calibrate(stream: MeasurementStream, config: Config,
              progress: Progress | None = None) -> Solution:
    """Calibrate a log with a position source: build the vehicle graph, solve, report.

    Raises SolveError with a one-line explanation for logs that cannot be solved.
    """
    tic = time.perf_counter()
    step = progress or (lambda stage, frac: None)
    vg, guess = initial_graph(stream, config, step, hold_mounting=True)
    step("solve", 0.0)
    res = solve_in_stages(vg, config.solver.max_iterations, config.solver.relative_tolerance,
                          step, verbose=config.solver.verbose)
    notes = []
    if guess.inputs.imu is not None and "rotation_rpy" in guess.inputs.imu.estimate:
        vg, res, note = release(vg, res, step)
        notes.append(note)
    step("marginals", 0.0)
    sol = assemble(vg, res, Reporting(METHOD), started=tic, notes=notes)
    if vg.inputs.dead_reckoned and vg.inputs.imu is not None:
        from roamcal.vehicle import dead_reckoning  # what IMU + wheels alone support

        sol = dead_reckoning.review(sol, config, lambda c: calibrate(stream, c, progress))
    step("done", 1.0)
    return sol


@dataclass
class StageReport:
    """What one stage of :func:`solve_in_stages` did: iterations, cost before and after."""

    name: str
    iterations: int
    initial_error: float
    final_error: float
    converged: bool


#: The stages of the last :func:`solve_in_stages` (for benchmarks and tests).
LAST_STAGES: list[StageReport] = []
#: Run stage one (IMU + fixes): off, since the start from the data made it unnecessary on every
#: case measured and it doubled the 1-hour solve (93.8 s against 40.4 s).
STAGE_ONE = False
STAGE_ONE_ITERATIONS = 30  # cap of the IMU + GNSS stage: it only has to come near the optimum
CALIB_ITERATIONS = 8  # Gauss-Newton steps on c0 alone, the trajectory held


def motion_graph(vg: VehicleGraph) -> VehicleGraph | None:
    """Return the IMU + position-fix part of the graph, the fixes without a robust kernel.

    The fixes the initial guess screened out as jumps are left out instead, so the plain
    least squares is not dragged by them. The odometry and magnetometer rows are left out (c0
    keeps its prior, and any C++ factor of theirs). None when the graph is that already.
    """
    from roamcal.models import gnss as gnss_model
    from roamcal.models.gnss import GnssSensor
    from roamcal.models.pose import PoseSensor
    from roamcal.vehicle.initial import screen_fixes

    keep_sensors = []
    for s in vg.sensors:
        if isinstance(s, GnssSensor):
            src = s.source
            ok = screen_fixes(src.t_s, src.enu, src.sigma)
            plain = replace(src, t_s=src.t_s[ok], enu=src.enu[ok], sigma=src.sigma[ok],
                            robust="none")
            keep_sensors.append(replace(s, source=plain, kidx=s.kidx[ok]))
        elif s is vg.imu or isinstance(s, PoseSensor):
            keep_sensors.append(s)
    if len(keep_sensors) == len(vg.sensors) and not any(
            isinstance(s, GnssSensor) and s.source.robust != "none" for s in vg.sensors):
        return None
    g = gtsam.NonlinearFactorGraph()
    fixes = {s.name for s in vg.gnss}
    for name, roles in vg.handles.items():
        for role, idx in roles.items():
            if name in fixes and role == "fixes":
                continue
            for i in idx:
                g.add(vg.nonlinear.at(i))
    from gtsam.symbol_shorthand import X

    for s in keep_sensors:
        if isinstance(s, GnssSensor) and not s.timed:
            src = s.source
            lever = src.lever_arm if s.lever_key is None else vg.values.atPoint3(s.lever_key)
            gnss_model.add_factors(g, [X(int(k)) for k in s.kidx], src.enu, src.sigma, "none",
                                   src.robust_k, s.lever_key, lever)
    return replace(vg, nonlinear=g, sensors=keep_sensors)


def placeholder_start(vg: VehicleGraph) -> bool:
    """True when an estimated gain in the log's own units has no configured start.

    Such a gain (``Physical.relative``: Ackermann k_speed/k_steer, wheel radii and track)
    starts from its spec default, a placeholder that can be orders of magnitude off (k_speed
    1 against 0.058 m/s per raw unit), and the c0 stage brings it near. From configured
    values it cost the joint solve iterations: 11 instead of 7 on a 10-minute drive whose
    config starts 10 % off, the c0 fit having fitted the initial trajectory's errors.
    """
    from roamcal.models import SPECS

    for s in vg.sensors:
        cfg = getattr(s, "config", None)
        if cfg is None or s is vg.imu:
            continue
        for name in cfg.estimate:
            try:
                phys = SPECS[cfg.kind].param(name).physical
            except KeyError:
                continue
            if phys is not None and phys.relative and name not in cfg.params:
                return True
    return False


def fit_calibration(vg: VehicleGraph, values: gtsam.Values,
                    iterations: int = CALIB_ITERATIONS) -> tuple[gtsam.Values, int]:
    """Return the values with c0 fitted to the rows at the held trajectory (Gauss–Newton).

    The odometry and magnetometer parameters start from the config (k_speed 1 for a raw-unit
    odometer without one): at the trajectory the IMU and the fixes found, their rows are
    nearly linear in c0, so a few steps on c0 alone, the prior included, put them near the
    optimum before the joint solve. A step is kept only when it lowers the cost.
    """
    if not vg.layout.dim:
        return values, 0
    from roamcal.vehicle.graph import C_KEY, poses_of

    rot, pos = poses_of(values)
    c = vg.cvec(values).copy()
    c_prior = np.asarray(vg.layout.initial, float)
    w_prior = 1.0 / np.asarray(vg.layout.prior_sigma, float)

    def cost(cv: np.ndarray) -> float:
        return (sum((s.row_error(rot, pos, cv) for s in vg.sensors), 0.0)
                + 0.5 * float(np.sum(((cv - c_prior) * w_prior) ** 2)))

    err = cost(c)
    done = 0
    for _ in range(iterations):
        h = np.diag(w_prior ** 2)
        g = (c - c_prior) * w_prior ** 2
        for s in vg.sensors:
            src = s.row_source(rot, pos, c)
            if src is None:
                continue
            r = src(0, vg.n_keyframes - 1)
            if r.jc is None or not len(r.interval):
                continue
            jc = r.jc.reshape(-1, len(c))
            h += jc.T @ jc
            g += jc.T @ r.e.reshape(-1)
        try:
            step = -np.linalg.solve(h, g)
        except np.linalg.LinAlgError:
            break
        new = c + step
        new_err = cost(new)
        if not (np.isfinite(new_err) and new_err < err):
            break
        small = (err - new_err) < 1e-6 * err
        c, err, done = new, new_err, done + 1
        if small:
            break
    out = gtsam.Values(values)
    out.update(C_KEY, c)
    return out, done


def solve_in_stages(vg: VehicleGraph, max_iterations: int, rel_tol: float,
                    progress: Progress | None = None, *, verbose: bool = False) -> LMResult:
    """Solve from the initial guess in stages, each starting where the one before stopped.

    1. IMU + position fixes, no robust kernel (:func:`motion_graph`): the trajectory and
       biases. A robust kernel applied far from the optimum rejects good fixes (962 of 1351
       on a 300 s drive whose start was 50 m off in a 30 s outage).
    2. c0 alone at that trajectory (:func:`fit_calibration`): odometry and magnetometer,
       when a gain starts from a placeholder (:func:`placeholder_start`) or the log has no
       position source (``Inputs.dead_reckoned``): then the start is the gyro's heading and
       the configured odometry's speed, and the gains must first agree with that trajectory
       (a 120 s diff-drive, IMU 0.96 m ahead of the axle, from a config 10 % off: without
       this stage the joint solve crept for 100 iterations and left gyro bias z 30 sigma off;
       with it, 4 + 8 iterations and 0.6 sigma).
    3. Everything, with the configured kernels, to convergence.
    The result's iterations count every stage's; :data:`LAST_STAGES` says what each did.
    """
    LAST_STAGES.clear()
    values = vg.values
    used = 0
    sub = motion_graph(vg) if max_iterations > 1 and STAGE_ONE else None
    try:
        if sub is not None:
            one = levenberg_marquardt(sub, min(STAGE_ONE_ITERATIONS, max_iterations), rel_tol,
                                      verbose=verbose)
            LAST_STAGES.append(StageReport("imu+fixes", one.iterations, one.initial_error,
                                           one.final_error, one.converged))
            values, used = one.values, one.iterations
        if vg.layout.dim and (placeholder_start(vg) or vg.inputs.dead_reckoned):
            before = row_error(vg, values)
            values, n = fit_calibration(vg, values)
            LAST_STAGES.append(StageReport("calibration", n, before, row_error(vg, values),
                                           True))
        res = levenberg_marquardt(replace(vg, values=values), max(1, max_iterations - used),
                                  rel_tol, progress, verbose=verbose)
    except SolveError:
        # a degenerate system from the staged start: the single solve from the guess decides
        LAST_STAGES.append(StageReport("staged start failed", used, 0.0, 0.0, False))
        used = 0
        res = levenberg_marquardt(vg, max_iterations, rel_tol, progress, verbose=verbose)
    LAST_STAGES.append(StageReport("all", res.iterations, res.initial_error, res.final_error,
                                   res.converged))
    res.iterations += used
    res.initial_error = float(total_error_of(vg, vg.values))
    return res


def total_error_of(vg: VehicleGraph, values: gtsam.Values) -> float:
    """Return the full graph's cost at the values (the stages' common yardstick)."""
    from roamcal.vehicle.lm import total_error

    return total_error(vg, values)
