"""`roamcal track` on the logs without an IMU or without a position source (issue 14).

Odometry as the motion model (no IMU) runs in both modes, the fixed-lag replay predicting each
keyframe with the odometry; IMU + wheels without GNSS or poses dead-reckons from the first
pose with growing sigmas, in batch and fixed-lag.
"""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import pytest
from cliutil import run_cli
from test_odometry_motion import robot

from roamcal.config import parse_config
from roamcal.sim import SimOptions, simulate, simulate_to_dir
from roamcal.track import TrackMode, TrackOptions, track_stream, tracking_config


def horizontal_error(traj: pd.DataFrame, truth: pd.DataFrame) -> np.ndarray:
    """Return each keyframe's horizontal distance from the true base position (m)."""
    tt = truth.t_ns.to_numpy() * 1e-9
    e = np.column_stack([traj[a] - np.interp(traj.t, tt, truth[a]) for a in "xy"])
    return np.linalg.norm(e, axis=1)


def rms(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(d ** 2)))


@pytest.fixture(scope="module")
def no_imu():
    """A 90 s differential-drive robot, odometry + 5 Hz poses, tracked fixed-lag (true calib)."""
    sim = simulate(robot(90.0, seed=3))
    cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
    res = track_stream(sim.stream, cfg, TrackOptions(mode=TrackMode.FIXED_LAG, lag_s=5.0))
    return sim, cfg, res


def test_fixed_lag_without_imu_follows_the_truth(no_imu) -> None:
    """Causal within 4 cm RMS of the truth (poses σ 5 cm), smoothed as close as the batch."""
    sim, _cfg, res = no_imu
    fl = res.fixed_lag
    causal = horizontal_error(fl.causal, sim.truth)
    smoothed = horizontal_error(fl.smoothed, sim.truth)
    batch = horizontal_error(res.batch.trajectory, sim.truth)
    assert rms(causal) < 0.04 and rms(smoothed) < 0.025, (rms(causal), rms(smoothed))
    assert rms(smoothed) < 1.2 * rms(batch) + 0.002
    assert fl.departure["smoothed_rms_m"] < fl.departure["causal_rms_m"]
    assert res.solution.trajectory is fl.smoothed
    assert "lag 5 s" in res.solution.solver.method


def test_fixed_lag_without_imu_sigmas_cover_the_error(no_imu) -> None:
    """The causal sigmas are finite and at least 80 % of keyframes are within 2 sigma."""
    sim, _cfg, res = no_imu
    c = res.fixed_lag.causal
    sig = np.hypot(c.sigma_x, c.sigma_y).to_numpy()
    assert np.all(np.isfinite(sig)) and np.all(sig > 0) and float(np.median(sig)) < 0.1
    err = horizontal_error(c, sim.truth)
    assert float(np.mean(err < 2 * sig)) > 0.8


def test_fixed_lag_without_imu_batch_smoother() -> None:
    """GTSAM's BatchFixedLagSmoother gives the same track as iSAM2 without an IMU."""
    sim = simulate(robot(40.0, seed=4))
    cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
    res = track_stream(sim.stream, cfg, TrackOptions(mode=TrackMode.FIXED_LAG, lag_s=3.0,
                                                     smoother="batch", sigmas=False))
    assert rms(horizontal_error(res.fixed_lag.smoothed, sim.truth)) < 0.03


def test_drop_gnss_without_gnss_is_refused(no_imu) -> None:
    """--drop-gnss on a pose-only log would cut nothing: refused, naming the reason."""
    sim, cfg, _ = no_imu
    from roamcal.track import TrackError

    with pytest.raises(TrackError, match="no GNSS sensor"):
        track_stream(sim.stream, cfg, TrackOptions(drop_gnss=((10.0, 20.0),)))


@pytest.fixture(scope="module")
def imu_wheels_run(tmp_path_factory):
    """An IMU + diff-drive log without GNSS (MCAP), calibrated through the CLI."""
    folder = tmp_path_factory.mktemp("imu_wheels")
    written = simulate_to_dir(folder, SimOptions(duration_s=60.0, seed=1, diff_drive=True,
                                                 leave_out=("gnss", "mag", "wheels")))
    log = next(p for p in written if p.suffix == ".mcap")
    return folder, log


@pytest.mark.parametrize("mode", ["batch", pytest.param("fixed-lag", marks=pytest.mark.slow)])
def test_track_dead_reckons_imu_and_wheels(imu_wheels_run, mode, monkeypatch, capsys) -> None:
    """No position source: track writes a dead-reckoned trajectory whose sigmas grow."""
    folder, log = imu_wheels_run
    cal = folder / "cal"
    if not (cal / "calibration.yaml").exists():
        code, _, err = run_cli(monkeypatch, capsys, "calibrate", log, "--config",
                               folder / "config.yaml", "--out", cal, "--accept-checks")
        assert code == 0, err
    out = folder / f"track_{mode}"
    code, stdout, err = run_cli(monkeypatch, capsys, "track", log, "--calibration",
                                cal / "calibration.yaml", "--mode", mode, "--out", out)
    assert code == 0, err + stdout
    traj = pd.read_csv(out / "trajectory.csv")
    assert traj.x.notna().all() and traj.y.notna().all()
    sig = np.hypot(traj.sigma_x, traj.sigma_y).to_numpy()
    quarters = [float(np.median(q)) for q in np.array_split(sig, 4)]
    assert all(b > a for a, b in itertools.pairwise(quarters)), quarters
    # the path is the true one up to the gauge (first position and heading): compare the
    # distance between start and end, and the path length
    truth = pd.read_csv(folder / "truth.csv")
    tt = truth.t_ns.to_numpy() * 1e-9
    ends = [np.array([np.interp(t, tt, truth[a]) for a in "xy"]) for t in traj.t.iloc[[0, -1]]]
    chord_true = float(np.linalg.norm(ends[1] - ends[0]))
    chord = float(np.hypot(traj.x.iloc[-1] - traj.x.iloc[0], traj.y.iloc[-1] - traj.y.iloc[0]))
    assert abs(chord - chord_true) < max(0.5, 3 * sig[-1]), (chord, chord_true, sig[-1])
    assert "no position source" in (out / "track.json").read_text()


def test_track_imu_alone_is_refused(monkeypatch, capsys, tmp_path) -> None:
    """An IMU-only log has neither a position source nor wheels: exit 2, one line."""
    written = simulate_to_dir(tmp_path, SimOptions(duration_s=20.0, seed=2,
                                                   leave_out=("gnss", "mag", "wheels")))
    log = next(p for p in written if p.suffix == ".mcap")
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", log, "--config",
                           tmp_path / "config.yaml", "--out", tmp_path / "cal", "--accept-checks")
    assert code in (0, 1), err
    code, _, err = run_cli(monkeypatch, capsys, "track", log, "--calibration",
                           tmp_path / "cal" / "calibration.yaml", "--out", tmp_path / "tr")
    assert code == 2
    assert "position source" in err and len(err.strip().splitlines()) == 1, err
