"""A start that does not need luck (issue 13 item 1): screened fixes, gaps, stages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from roamcal import pipeline, sim
from roamcal.config import parse_config
from roamcal.sim import SimOptions, simulate
from roamcal.vehicle.calibrate import LAST_STAGES, calibrate
from roamcal.vehicle.initial import screen_fixes, start
from roamcal.vehicle.inputs import prepare


def _truth_at(res, t0_ns: int, t: np.ndarray, cols: str = "xyz") -> np.ndarray:
    tt = (res.truth.t_ns.to_numpy() - t0_ns) * 1e-9
    return np.column_stack([np.interp(t, tt, res.truth[c]) for c in cols])


def test_screen_keeps_every_fix_in_turns_and_drops_a_jumping_burst() -> None:
    res = simulate(SimOptions(duration_s=120.0, seed=1))
    g = prepare(res.stream, parse_config(res.config)).gnss[0]
    assert screen_fixes(g.t_s, g.enu, g.sigma).all()
    enu = g.enu.copy()
    enu[200:205, 1] += 2000.0  # one second 2 km north
    enu[400, 0] += 30.0
    ok = screen_fixes(g.t_s, enu, g.sigma)
    assert np.flatnonzero(~ok).tolist() == [200, 201, 202, 203, 204, 400]


def test_start_through_a_30_s_outage_follows_the_imu_not_the_chord() -> None:
    res = simulate(SimOptions(duration_s=120.0, seed=0, gnss_outage_s=(60.0, 90.0)))
    guess = start(prepare(res.stream, parse_config(res.config)))
    t = guess.inputs.t_key
    err = np.linalg.norm(guess.pos - _truth_at(res, guess.inputs.t0_ns, t), axis=1)
    gap = (t > 60.0) & (t < 90.0)
    assert err[gap].max() < 5.0  # the chord across it is up to 50 m off
    assert np.median(err[~gap]) < 1.0


def _calibrated(outage):
    res = simulate(SimOptions(duration_s=300.0, gnss_outage_s=outage))
    return res, calibrate(res.stream, parse_config(res.config))


@pytest.mark.slow
def test_outage_calibrates_as_the_drive_without_it() -> None:
    """300 s with a 30 s GNSS outage in its middle: the same calibration within 1 sigma."""
    _, base = _calibrated(None)
    _, gap = _calibrated((135.0, 165.0))
    assert gap.solver.converged and base.solver.converged
    # the config starts every gain from a value (10 % off): no c0 stage before the joint solve
    assert [s.name for s in LAST_STAGES] == ["all"]
    for p in base.params:
        if not p.estimated or p.sigma is None:
            continue
        q = gap.param(p.sensor, p.name)
        diff = np.abs(np.asarray(q.value, float) - np.asarray(p.value, float))
        assert np.all(diff <= np.asarray(q.sigma, float)), p.key
    assert gap.residuals["gnss"].downweighted <= base.residuals["gnss"].downweighted


@pytest.mark.slow
def test_csv_drive_without_config_converges_to_physical_values(tmp_path: Path) -> None:
    sim.simulate_to_dir(tmp_path, SimOptions(duration_s=120.0), formats=("csv",))
    csvs = [p for p in tmp_path.rglob("*.csv") if p.parent != tmp_path]
    assert {p.stem for p in csvs} == {"imu", "gnss", "mag", "wheels"}
    result = pipeline.calibrate(sorted(csvs), None)
    assert [s.name for s in LAST_STAGES] == ["calibration", "all"]  # k_speed starts at 1
    sol = result.solution
    assert sol.solver.converged and sol.solver.iterations < 30
    truth = sim.simulate(SimOptions(duration_s=120.0)).calibration["sensors"]
    # the IMU rotation is held at its alignment with the motion (about 1 deg off without a
    # config): physical values, not within the sigmas of a rotation it does not estimate
    for sensor, name, tol in (("imu", "gyro_bias", 1e-3), ("imu", "accel_bias", 0.05),
                              ("wheels", "k_speed", 0.01 * 0.0584)):
        p = sol.param(sensor, name)
        err = np.abs(np.asarray(p.value, float) - np.asarray(truth[sensor][name]["value"]))
        assert np.all(err <= tol), (p.key, err)
    lever = sol.param("gnss", "lever_arm")
    assert np.linalg.norm(lever.value - np.asarray(truth["gnss"]["lever_arm"]["value"])) < 0.5
    gnss = sol.residuals["gnss"]
    assert gnss.downweighted < 0.1 * len(gnss.table)
    # no config: k_speed's default 1 is a placeholder, so no ratio check fires against it
    assert result.checks.status == "passed", [f.message for f in result.checks.failed]
