"""The YAML config: sensors, their sources, noise, initial parameters and what to estimate.

- :mod:`~roamcal.config.schema`: the frozen dataclasses every other module reads.
- :mod:`~roamcal.config.validate`: YAML to a validated :class:`Config` (one-line
  :class:`~roamcal.errors.ConfigError` naming file, key and fix), and back.
- :mod:`~roamcal.config.defaults`: the one table of what a generated config estimates.
- :mod:`~roamcal.config.calibration_file`: calibration.yaml read back and merged into a config.

Importing this package loads neither gtsam nor pandas (see ``tests/test_config.py``).
"""

from __future__ import annotations

from roamcal.config.calibration_file import (
    calibration_datum,
    load_calibration,
    merge_calibration,
    sensor_entries,
)
from roamcal.config.defaults import DEFAULT_ESTIMATE, default_estimate
from roamcal.config.schema import Config, Datum, SensorConfig, SolverConfig
from roamcal.config.validate import (
    closest,
    did_you_mean,
    dump_config,
    load_config,
    parse_config,
)

__all__ = [
    "DEFAULT_ESTIMATE", "Config", "Datum", "SensorConfig", "SolverConfig", "calibration_datum",
    "closest", "default_estimate", "did_you_mean", "dump_config", "load_calibration",
    "load_config", "merge_calibration", "parse_config", "sensor_entries",
]
