"""Output writers: one module per file a run leaves in its folder.

``calibration`` (calibration.yaml, and reading one back into a config), ``trajectory``
(trajectory.csv), ``residuals`` (residuals.json); ``summary`` and ``junit`` serve batch runs.
:func:`write_outputs` writes a run's files, each atomically (roamcal.fsutil).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from roamcal.config import Config, dump_config
from roamcal.fsutil import atomic_write_text
from roamcal.solution import Solution
from roamcal.stream import MeasurementStream

CALIBRATION_FILE = "calibration.yaml"
TRAJECTORY_FILE = "trajectory.csv"
RESIDUALS_FILE = "residuals.json"
CONFIG_USED_FILE = "config.used.yaml"
OUTPUT_FILES = (CALIBRATION_FILE, TRAJECTORY_FILE, RESIDUALS_FILE, CONFIG_USED_FILE)


def write_outputs(out_dir: str | Path, solution: Solution, config: Config,
                  logs: Sequence[str | Path] = (),
                  stream: MeasurementStream | None = None) -> list[Path]:
    """Write calibration.yaml, trajectory.csv, residuals.json and config.used.yaml; list them."""
    from roamcal.report import calibration, residuals, trajectory

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [
        trajectory.write_trajectory(out / TRAJECTORY_FILE, solution.trajectory),
        residuals.write_residuals(out / RESIDUALS_FILE, solution),
    ]
    atomic_write_text(out / CONFIG_USED_FILE, dump_config(config))
    paths.append(out / CONFIG_USED_FILE)
    # calibration.yaml last: its presence marks a finished run
    paths.append(calibration.write_calibration(out / CALIBRATION_FILE, solution, config=config,
                                               logs=logs, stream=stream))
    return paths


__all__ = ["CALIBRATION_FILE", "CONFIG_USED_FILE", "OUTPUT_FILES", "RESIDUALS_FILE",
           "TRAJECTORY_FILE", "write_outputs"]
