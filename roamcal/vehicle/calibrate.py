"""Calibrate a log with a position source: prepare, guess, build, solve, refine, assemble.

The orchestration only (as Kalibr's ``IccCalibrator``): every sensor-kind detail is in the
sensor objects of :mod:`roamcal.models`, every step in its own module of this package.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from roamcal.config import Config
from roamcal.models import SPECS
from roamcal.solution import Solution
from roamcal.stream import MeasurementStream, SensorKind
from roamcal.vehicle.assemble import Reporting, assemble
from roamcal.vehicle.graph import VehicleGraph, build
from roamcal.vehicle.initial import InitialGuess, start
from roamcal.vehicle.inputs import prepare
from roamcal.vehicle.lm import levenberg_marquardt
from roamcal.vehicle.mounting import MAX_PROFILE_KEYFRAMES, refine_mounting

Progress = Callable[[str, float], None]
METHOD = "LevenbergMarquardt (hand-driven, explicit time ordering)"


def initial_graph(stream: MeasurementStream, config: Config, step: Progress
                  ) -> tuple[VehicleGraph, InitialGuess]:
    """Prepare the inputs, check the IMU mounting, guess the start and build the graph."""
    step("prepare", 0.0)
    guess = start(prepare(stream, config))
    step("build", 0.0)
    vg = build(guess.inputs, guess.rot, guess.pos, guess.vel, gyro_bias=guess.gyro_bias,
               accel_bias=guess.accel_bias)
    return vg, guess


def calibrate(stream: MeasurementStream, config: Config,
              progress: Progress | None = None) -> Solution:
    """Calibrate a log with a position source: build the vehicle graph, solve, report.

    Raises SolveError with a one-line explanation for logs that cannot be solved.
    """
    tic = time.perf_counter()
    step = progress or (lambda stage, frac: None)
    vg, guess = initial_graph(stream, config, step)
    step("solve", 0.0)
    res = levenberg_marquardt(vg, config.solver.max_iterations, config.solver.relative_tolerance,
                              step, verbose=config.solver.verbose)
    mounting_sigma = guess.mounting_sigma
    notes = []
    imu = vg.inputs.imu
    if "rotation_rpy" in imu.estimate:
        if vg.n_keyframes <= MAX_PROFILE_KEYFRAMES:
            vg, res, prof_sigma, note = refine_mounting(vg, res, step)
            notes.append(note)
            spec_sigma = np.asarray(SPECS[SensorKind.IMU].param("rotation_rpy").prior_sigma)
            mounting_sigma = np.where(np.isfinite(prof_sigma), prof_sigma, spec_sigma)
        else:
            notes.append(f"IMU {imu.name}: rotation_rpy kept from the pre-solve alignment: the "
                         f"log is too long to profile it (> {MAX_PROFILE_KEYFRAMES} keyframes); "
                         f"calibrate it on a shorter stretch")
    step("marginals", 0.0)
    sol = assemble(vg, res, Reporting(METHOD), started=tic, mounting_sigma=mounting_sigma,
                   notes=notes)
    step("done", 1.0)
    return sol
