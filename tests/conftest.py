"""Simulated logs shared by the test modules, each simulated (and solved) once per session.

Folders are written under pytest's session temporary directory and only read by the tests;
a test that changes a run's files copies them first. In-memory drives come from
:func:`sim_drive`, which hands every caller its own copy of the one simulation.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path

import pytest
from click.testing import CliRunner
from simrun import SimRun, simulated_run

from roamcal import sim
from roamcal.cli import cli


@pytest.fixture(scope="session")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> SimRun:
    """A 30 s simulated drive (seed 0, MCAP) calibrated by ``pipeline.calibrate``."""
    return simulated_run(tmp_path_factory.mktemp("sim_run"))


@pytest.fixture(scope="session")
def drive_40s(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 40 s drive (seed 3) written by ``roamcal simulate`` as MCAP and ROS 1 bag.

    The folder holds drive.mcap, drive.bag, config.yaml (reads either by topic), truth.yaml,
    truth.csv and truth.tum.
    """
    folder = tmp_path_factory.mktemp("drive_40s")
    result = CliRunner().invoke(cli, ["simulate", "--out", str(folder), "--duration", "40",
                                      "--seed", "3", "--format", "mcap", "--format", "ros1"])
    assert result.exit_code == 0, result.output
    return folder


@pytest.fixture(scope="session")
def drives_20s(tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    """Three 20 s drives (seeds 1, 2, 3), each in its own folder as ``car<seed>/drive.mcap``.

    Every log has the same file name, as a fleet's logs often do; each folder holds its own
    config.yaml and truth.yaml.
    """
    root = tmp_path_factory.mktemp("drives_20s")
    logs = {}
    for seed in (1, 2, 3):
        folder = root / f"car{seed}"
        sim.simulate_to_dir(folder, sim.SimOptions(duration_s=20.0, seed=seed),
                            formats=("mcap",))
        logs[seed] = folder / "drive.mcap"
    return logs


@pytest.fixture(scope="session")
def sim_drive() -> Callable[..., sim.SimResult]:
    """Return ``sim_drive(**SimOptions fields)``: a drive simulated once, a copy per call."""
    cache: dict[tuple[tuple[str, object], ...], sim.SimResult] = {}

    def make(**options: object) -> sim.SimResult:
        key = tuple(sorted(options.items()))
        if key not in cache:
            cache[key] = sim.simulate(sim.SimOptions(**options))  # type: ignore[arg-type]
        return copy.deepcopy(cache[key])

    return make
