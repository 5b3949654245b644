"""The calibrate pipeline: config → measurement stream → vehicle or attitude-only solve → files.

:func:`calibrate` is what ``roamcal calibrate`` and ``roamcal batch`` run. A log with a position
source (GNSS or absolute pose) goes to the vehicle graph
(:func:`roamcal.vehicle.calibrate.calibrate`); a log with an IMU and no position source goes to
the attitude-only graph (:func:`roamcal.attitude.calibrate_attitude`). Without a config, ROS
logs are mapped by message type (the importers' auto mapping) and the usual parameters of each
kind are estimated.

Output folder rule (``roamcal calibrate``): a folder that already holds a calibration.yaml from
an earlier run is not written into unless ``force``; with ``force`` every output file is
replaced atomically, so the folder never mixes two runs' files.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from roamcal.checks import CheckReport, run_checks
from roamcal.config import Config, default_estimate, parse_config
from roamcal.errors import RoamcalError, SolveError
from roamcal.models import SPECS
from roamcal.models.pose import planar_source
from roamcal.report import CALIBRATION_FILE, OUTPUT_FILES, write_outputs
from roamcal.solution import Solution
from roamcal.stream import MeasurementStream, SensorKind

Progress = Callable[[str, float | None], None]

class OutputExists(RoamcalError):
    """The output folder holds an earlier run's calibration and --force was not given."""


@dataclass
class RunResult:
    """What one calibrate run read, solved and wrote."""

    solution: Solution
    stream: MeasurementStream
    config: Config
    pipeline: str  # "vehicle" | "attitude-only"
    out_dir: Path | None = None
    files: list[Path] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)  # load, solve, write
    auto_config: bool = False
    skipped: list[str] = field(default_factory=list)  # calibration entries the config lacks
    checks: CheckReport = field(default_factory=CheckReport)  # the built-in quality checks

    @property
    def messages(self) -> int:
        """Number of measurements read (over all sensors)."""
        return self.stream.n_messages


def summary_doc(result: RunResult) -> dict[str, Any]:
    """Return what ``calibrate --json`` prints: parameters, sigmas, convergence and checks.

    Parameter entries are calibration.yaml's (value, sigma, unit, estimated, observable,
    note), keyed ``sensor.param``; ``checks`` (first) holds the built-in quality checks
    (``status``, ``failed``, ``checked``, as calibration.yaml's ``checks:``) and what a
    reviewer should look at: the notes, strong correlations, noise hints from the residuals
    and the magnetometer spread.
    """
    from roamcal.report.calibration import (
        correlation_entries,
        param_entry,
        plain,
        solver_entry,
    )
    from roamcal.report.residuals import residuals_doc, stat_rows

    sol = result.solution
    res = residuals_doc(sol)
    return {
        "checks": {
            **result.checks.as_doc(),
            "notes": list(sol.notes),
            "correlations": correlation_entries(sol),
            "noise_hints": [{"sensor": r["sensor"], "component": r["component"],
                             "hint": r["hint"]} for r in stat_rows(res) if r["hint"]],
            "field_norm_spread": plain(sol.extras.get("field_norm_spread")),
            "ignored_calibration_keys": list(result.skipped),
        },
        "pipeline": result.pipeline,
        "converged": bool(sol.solver.converged),
        "solver": solver_entry(sol),
        "parameters": {p.key: param_entry(p) for p in sol.params},
        "residuals": res["sensors"],
        "auto_config": result.auto_config,
        "sensors": {n: sc.kind.value for n, sc in result.config.sensors.items()},
        "seconds": {k: round(v, 3) for k, v in result.seconds.items()},
        "out_dir": None if result.out_dir is None else str(result.out_dir),
        "files": [str(f) for f in result.files],
    }


def default_out_dir(logs: Sequence[str | Path]) -> Path:
    """Return ``./roamcal_out/<stem of the first log>``."""
    first = Path(logs[0])
    stem = first.name if first.is_dir() else first.stem
    return Path("roamcal_out") / stem


def check_out_dir(out_dir: Path, force: bool) -> None:
    """Refuse an output folder holding an earlier run's calibration.yaml unless ``force``.

    The folder itself is checked (``fsutil.require_writable_folder``) and locked before this.
    """
    if (out_dir / CALIBRATION_FILE).exists() and not force:
        present = ", ".join(f for f in OUTPUT_FILES if (out_dir / f).exists())
        raise OutputExists(f"{out_dir} already holds an earlier run's outputs ({present}); pass "
                           f"--force to replace them, or --out a new folder")


def config_from_stream(stream: MeasurementStream) -> Config:
    """Return a config naming the stream's sensors (auto-mapped topics), estimating defaults."""
    doc: dict[str, object] = {"sensors": {}}
    attitude_only = choose_pipeline(stream) == "attitude-only"
    for name, data in stream.items():
        estimate = default_estimate(data.kind, attitude_only=attitude_only)
        entry: dict[str, object] = {"kind": data.kind.value, "estimate": list(estimate)}
        if data.source.topic:
            entry["topic"] = data.source.topic
        else:
            entry["file"] = Path(data.source.file).name
        if data.kind == SensorKind.MAGNETOMETER and "mag" in data.units:
            entry["units"] = {"mag": data.units["mag"]}
        if data.kind == SensorKind.POSE and planar_source(data):
            entry["planar"] = True  # as inspect's starter config: amcl, 2-D SLAM
        doc["sensors"][name] = entry  # type: ignore[index]
    return parse_config(doc, "<auto: sensors mapped by message type>")


ODOMETRY_KINDS = (SensorKind.ACKERMANN, SensorKind.DIFF_DRIVE, SensorKind.ODOMETRY)


def motion_model(stream: MeasurementStream) -> str | None:
    """Return what links the vehicle graph's keyframes: 'imu', 'odometry' (no IMU), or None."""
    if stream.of_kind(SensorKind.IMU):
        return "imu"
    if any(stream.of_kind(k) for k in ODOMETRY_KINDS):
        return "odometry"
    return None


def choose_pipeline(stream: MeasurementStream) -> str:
    """Return 'vehicle' for a log with GNSS or poses, 'attitude-only' for IMU without them.

    The vehicle graph's keyframes are linked by the IMU, or without one by the wheel odometry.
    """
    if stream.of_kind(SensorKind.GNSS) or stream.of_kind(SensorKind.POSE):
        if motion_model(stream) is None:
            raise SolveError("the log has a position source but neither an IMU nor wheel "
                             "odometry; roamcal's vehicle graph needs one of them (kind: imu, "
                             "or ackermann, diff_drive, odometry) to link the poses")
        return "vehicle"
    if stream.of_kind(SensorKind.IMU):
        if any(stream.of_kind(k) for k in (SensorKind.ACKERMANN, SensorKind.DIFF_DRIVE,
                                           SensorKind.ODOMETRY)):
            return "vehicle"  # IMU + wheels, no position source: vehicle/dead_reckoning.py
        return "attitude-only"
    kinds = ", ".join(sorted({d.kind.value for d in stream.values()})) or "none"
    raise SolveError(f"nothing to calibrate: the log holds no IMU and no GNSS/pose (sensors: "
                     f"{kinds}); add them to the config or check the topics with roamcal inspect")


@dataclass
class Readiness:
    """What calibrate would make of a log and config, found before any solve."""

    pipeline: str | None  # "vehicle" | "attitude-only" | None (refused before choosing)
    problems: list[str] = field(default_factory=list)  # what calibrate would refuse
    notes: list[str] = field(default_factory=list)  # what it would do that the config lacks

    @property
    def ok(self) -> bool:
        """True when calibrate would start the solve."""
        return not self.problems


def config_notes(config: Config) -> list[str]:
    """Return what the graphs would do that the config does not say (no silent guesses)."""
    notes = [sc.field_note() for sc in config.sensors.values() if sc.field_unset]
    for sc in config.sensors.values():
        if sc.kind == SensorKind.ACKERMANN and "wheelbase" not in sc.params \
                and "wheelbase" not in sc.estimate:
            notes.append(f"{sc.name}.wheelbase: not given; held at the default "
                         f"{SPECS[sc.kind].param('wheelbase').default:g} m, and k_steer and "
                         f"steer_offset are relative to it: set params.wheelbase (m)")
    return notes


def check(stream: MeasurementStream, config: Config) -> Readiness:
    """Run every check calibrate makes before the solve, without solving.

    ``calibrate`` refuses a log on the first problem found here; ``inspect --config`` lists
    them all. Vehicle logs: the graph inputs, the IMU mounting against gravity and the motion
    check of the initial guess; attitude-only logs: the IMU and magnetometer inputs.
    """
    notes = config_notes(config)
    problems = [f"sensor {n!r} ({sc.kind.value}, {sc.source_label}) has no usable readings "
                f"in the log: check its topic/file in the config"
                for n, sc in config.sensors.items() if n not in stream or not len(stream[n])]
    try:
        which: str | None = choose_pipeline(stream)
    except SolveError as err:
        return Readiness(None, [*problems, str(err)], notes)
    try:
        if which == "vehicle":
            from roamcal.vehicle.initial import start
            from roamcal.vehicle.inputs import prepare

            inp = prepare(stream, config)
            if inp.imu is None:
                from roamcal.vehicle.odometry_start import start as odometry_start

                notes.extend(odometry_start(inp).inputs.notes)
            else:
                notes.extend(start(inp).inputs.notes)
        else:
            from roamcal.attitude import check_inputs
            from roamcal.checks import position_source

            notes.extend(check_inputs(stream, config))
            notes.extend(f"calibrate's check {f.name} would fail: {f.message}"
                         for f in position_source(stream)[0])
    except SolveError as err:
        if str(err) not in " ".join(problems):
            problems.append(str(err))
    return Readiness(which, problems, list(dict.fromkeys(notes)))


def solve(stream: MeasurementStream, config: Config, progress: Progress | None = None
          ) -> tuple[Solution, str]:
    """Run the pipeline the stream calls for; return its solution and name."""
    which = choose_pipeline(stream)
    if which == "vehicle":
        from roamcal.vehicle.calibrate import calibrate as vehicle_calibrate

        return vehicle_calibrate(stream, config, progress), which
    from roamcal.attitude import calibrate_attitude

    return calibrate_attitude(stream, config, progress), which


def _sensor_units(config: Config, stream: MeasurementStream) -> Config:
    """Record each auto-mapped magnetometer's unit in the effective config."""
    sensors = dict(config.sensors)
    for name, sc in sensors.items():
        if sc.kind == SensorKind.MAGNETOMETER and name in stream and not sc.units:
            unit = stream[name].units.get("mag")
            if unit:
                sensors[name] = replace(sc, units={"mag": unit})
    return replace(config, sensors=sensors)


def _effective_noise(config: Config, solution: Solution) -> Config:
    """Record reading sigmas the solve chose (e.g. estimated from residuals) in the config."""
    chosen = solution.extras.get("mag_reading_sigma")
    if not isinstance(chosen, dict):
        return config
    sensors = dict(config.sensors)
    for name, sigma in chosen.items():
        if name in sensors and "mag" not in sensors[name].noise:
            sensors[name] = replace(sensors[name],
                                    noise={**sensors[name].noise, "mag": float(sigma)})
    return replace(config, sensors=sensors)


def calibrate(logs: Sequence[str | Path], config: Config | None = None,
              out_dir: str | Path | None = None, *, progress: Progress | None = None,
              calibration: str | Path | None = None,
              on_stream: Callable[[MeasurementStream], None] | None = None,
              accept_checks: bool = False) -> RunResult:
    """Calibrate the logs and, if ``out_dir`` is given, write the run's files there (OUTPUT_FILES).

    ``calibration``: an earlier calibration.yaml whose values become initial values.
    ``on_stream`` sees the stream right after import (the CLI prints the drop summary).
    The built-in quality checks (:mod:`roamcal.checks`) run on the solution and go into the
    files; a failed one raises nothing here (``result.checks.blocking``: the CLI exits 1).
    ``accept_checks`` records the failures as accepted (warnings).
    """
    from roamcal.io import load_stream

    if not logs:
        raise RoamcalError("no log given")
    step = progress or (lambda stage, frac: None)
    tic = time.perf_counter()
    step("import", None)
    stream = load_stream(list(logs), config)
    auto = config is None
    if config is None:
        config = config_from_stream(stream)
    skipped: list[str] = []
    if calibration is not None:
        from roamcal.config import merge_calibration

        config, skipped = merge_calibration(config, calibration)
    config = _sensor_units(config, stream)
    ready = check(stream, config)
    if ready.problems:
        raise SolveError(ready.problems[0])
    seconds = {"load": time.perf_counter() - tic}
    if on_stream is not None:
        on_stream(stream)
    tic = time.perf_counter()
    solution, which = solve(stream, config, progress)
    seconds["solve"] = time.perf_counter() - tic
    config = _effective_noise(config, solution)
    solution.checks = run_checks(solution, config, stream=stream, pipeline=which,
                                 accepted=accept_checks)
    result = RunResult(solution=solution, stream=stream, config=config, pipeline=which,
                       seconds=seconds, auto_config=auto, skipped=skipped,
                       checks=solution.checks)
    if out_dir is not None:
        tic = time.perf_counter()
        step("write", None)
        result.out_dir = Path(out_dir)
        result.files = write_outputs(out_dir, solution, config, logs=logs, stream=stream)
        seconds["write"] = time.perf_counter() - tic
    return result
