"""Calibrate a log with a position source: prepare, guess, build, solve, mounting, assemble.

The orchestration only (as Kalibr's ``IccCalibrator``): every sensor-kind detail is in the
sensor objects of :mod:`roamcal.models`, every step in its own module of this package.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from roamcal.config import Config
from roamcal.solution import Solution
from roamcal.stream import MeasurementStream
from roamcal.vehicle.assemble import Reporting, assemble
from roamcal.vehicle.graph import VehicleGraph, build
from roamcal.vehicle.initial import InitialGuess, start
from roamcal.vehicle.inputs import prepare
from roamcal.vehicle.lm import levenberg_marquardt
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
    guess = start(prepare(stream, config))
    step("build", 0.0)
    inp = held(guess.inputs) if hold_mounting else guess.inputs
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
    res = levenberg_marquardt(vg, config.solver.max_iterations, config.solver.relative_tolerance,
                              step, verbose=config.solver.verbose)
    notes = []
    if "rotation_rpy" in guess.inputs.imu.estimate:
        vg, res, note = release(vg, res, step)
        notes.append(note)
    step("marginals", 0.0)
    sol = assemble(vg, res, Reporting(METHOD), started=tic, notes=notes)
    step("done", 1.0)
    return sol
