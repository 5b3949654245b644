"""A simulated drive calibrated into a folder: the run the report and output-file tests read."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from roamcal import pipeline, sim
from roamcal.config import Config, load_config


@dataclass(frozen=True)
class SimRun:
    """A simulated drive (MCAP) and its calibrate run in ``out``."""

    log: Path
    config: Config
    out: Path
    result: pipeline.RunResult


def simulated_run(folder: Path, *, duration_s: float = 30.0, seed: int = 0) -> SimRun:
    """Simulate a drive (MCAP), calibrate it into folder/out and return what was made."""
    written = sim.simulate_to_dir(folder, sim.SimOptions(duration_s=duration_s, seed=seed),
                                  formats=("mcap",))
    log = next(p for p in written if p.suffix == ".mcap")
    config = load_config(folder / "config.yaml")
    result = pipeline.calibrate([log], config, folder / "out")
    return SimRun(log, config, folder / "out", result)
