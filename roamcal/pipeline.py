"""The calibrate pipeline: config → measurement stream → vehicle or attitude-only solve → files.

:func:`calibrate` is what ``roamcal calibrate`` and ``roamcal batch`` run. A log with a position
source (GNSS or absolute pose) goes to the vehicle graph (:func:`roamcal.solve.calibrate`); a
log with an IMU and no position source goes to the attitude-only graph
(:func:`roamcal.attitude.calibrate_attitude`). Without a config, ROS logs are mapped by message
type (the importers' auto mapping) and the usual parameters of each kind are estimated.

Output folder rule (``roamcal calibrate``): a folder that already holds a calibration.yaml from
an earlier run is not written into unless ``force``; with ``force`` every output file is
replaced atomically, so the folder never mixes two runs' files.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

from roamcal.config import Config, parse_config
from roamcal.errors import RoamcalError, SolveError
from roamcal.fsutil import writable_folder_problem
from roamcal.report import CALIBRATION_FILE, OUTPUT_FILES, write_outputs
from roamcal.solution import Solution
from roamcal.stream import MeasurementStream, SensorKind

Progress = Callable[[str, float | None], None]

#: What a run without a config estimates, per kind (wheelbase stays fixed: it trades with k_steer).
DEFAULT_ESTIMATE: dict[SensorKind, tuple[str, ...]] = {
    SensorKind.IMU: ("gyro_bias", "accel_bias"),
    SensorKind.GNSS: ("lever_arm",),
    SensorKind.MAGNETOMETER: ("hard_iron", "soft_iron", "field"),
    SensorKind.ACKERMANN: ("k_speed", "k_steer", "steer_offset"),
    SensorKind.DIFF_DRIVE: ("wheel_radius_left", "wheel_radius_right", "track_width"),
    SensorKind.ODOMETRY: ("speed_scale", "yaw_rate_scale"),
    SensorKind.POSE: (),
}


class OutputError(RoamcalError):
    """The output folder cannot be made or written into."""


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

    @property
    def messages(self) -> int:
        """Number of measurements read (over all sensors)."""
        return self.stream.n_messages


def default_out_dir(logs: Sequence[str | Path]) -> Path:
    """Return ``./roamcal_out/<stem of the first log>``."""
    first = Path(logs[0])
    stem = first.name if first.is_dir() else first.stem
    return Path("roamcal_out") / stem


def check_out_dir(out_dir: Path, force: bool) -> None:
    """Refuse an output folder holding an earlier run's calibration.yaml unless ``force``."""
    problem = writable_folder_problem(out_dir)
    if problem is not None:
        raise OutputError(f"--out {out_dir}: {problem}; pass --out a folder you can write to")
    if (out_dir / CALIBRATION_FILE).exists() and not force:
        present = ", ".join(f for f in OUTPUT_FILES if (out_dir / f).exists())
        raise OutputExists(f"{out_dir} already holds an earlier run's outputs ({present}); pass "
                           f"--force to replace them, or --out a new folder")


def config_from_stream(stream: MeasurementStream) -> Config:
    """Return a config naming the stream's sensors (auto-mapped topics), estimating defaults."""
    doc: dict[str, object] = {"sensors": {}}
    attitude_only = choose_pipeline(stream) == "attitude-only"
    for name, data in stream.items():
        entry: dict[str, object] = {"kind": data.kind.value,
                                    "estimate": list(DEFAULT_ESTIMATE[data.kind])}
        if attitude_only and data.kind == SensorKind.IMU:
            entry["estimate"] = [*DEFAULT_ESTIMATE[data.kind], "gyro_scale"]  # seen by turning
        if data.source.topic:
            entry["topic"] = data.source.topic
        else:
            entry["file"] = Path(data.source.file).name
        if data.kind == SensorKind.MAGNETOMETER and "mag" in data.units:
            entry["units"] = {"mag": data.units["mag"]}
        doc["sensors"][name] = entry  # type: ignore[index]
    return parse_config(doc, "<auto: sensors mapped by message type>")


def choose_pipeline(stream: MeasurementStream) -> str:
    """Return 'vehicle' for a log with GNSS or poses, 'attitude-only' for IMU without them."""
    if stream.of_kind(SensorKind.GNSS) or stream.of_kind(SensorKind.POSE):
        if not stream.of_kind(SensorKind.IMU):
            raise SolveError("the log has a position source but no IMU; roamcal's vehicle graph "
                             "needs an IMU (kind: imu) to link the poses")
        return "vehicle"
    if stream.of_kind(SensorKind.IMU):
        return "attitude-only"
    kinds = ", ".join(sorted({d.kind.value for d in stream.values()})) or "none"
    raise SolveError(f"nothing to calibrate: the log holds no IMU and no GNSS/pose (sensors: "
                     f"{kinds}); add them to the config or check the topics with roamcal inspect")


def solve(stream: MeasurementStream, config: Config, progress: Progress | None = None
          ) -> tuple[Solution, str]:
    """Run the pipeline the stream calls for; return its solution and name."""
    which = choose_pipeline(stream)
    if which == "vehicle":
        from roamcal.solve import calibrate as vehicle_calibrate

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
              on_stream: Callable[[MeasurementStream], None] | None = None) -> RunResult:
    """Calibrate the logs and, if ``out_dir`` is given, write the four output files there.

    ``calibration``: an earlier calibration.yaml whose values become initial values.
    ``on_stream`` sees the stream right after import (the CLI prints the drop summary).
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
        from roamcal.report.calibration import merge_calibration

        config, skipped = merge_calibration(config, calibration)
    config = _sensor_units(config, stream)
    seconds = {"load": time.perf_counter() - tic}
    if on_stream is not None:
        on_stream(stream)
    tic = time.perf_counter()
    solution, which = solve(stream, config, progress)
    seconds["solve"] = time.perf_counter() - tic
    config = _effective_noise(config, solution)
    result = RunResult(solution=solution, stream=stream, config=config, pipeline=which,
                       seconds=seconds, auto_config=auto, skipped=skipped)
    if out_dir is not None:
        tic = time.perf_counter()
        step("write", None)
        result.out_dir = Path(out_dir)
        result.files = write_outputs(out_dir, solution, config, logs=logs, stream=stream)
        seconds["write"] = time.perf_counter() - tic
    return result
