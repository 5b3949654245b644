"""Fixed-lag replay: close to the batch track, causal, timed, through outages, both smoothers."""

from __future__ import annotations

import numpy as np
import pytest

from roamcal.config import parse_config
from roamcal.errors import RoamcalError
from roamcal.sim import SimOptions, simulate
from roamcal.stream import MeasurementStream, SensorData
from roamcal.track import TrackMode, TrackOptions, batch_track, track_stream, tracking_config
from roamcal.vehicle import fixedlag


def _truth_error(traj, truth) -> np.ndarray:
    tt = truth.t_ns.to_numpy() * 1e-9
    e = np.column_stack([traj[a] - np.interp(traj.t, tt, truth[a]) for a in "xyz"])
    return np.linalg.norm(e, axis=1)


@pytest.fixture(scope="module")
def drive():
    """A 2-minute drive with a 20 s GNSS cut, tracked in fixed-lag mode (true calibration)."""
    sim = simulate(SimOptions(duration_s=120.0, seed=41))
    cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
    res = track_stream(sim.stream, cfg, TrackOptions(mode=TrackMode.FIXED_LAG, lag_s=5.0,
                                                     drop_gnss=((60.0, 80.0),),
                                                     sigmas=False))
    return sim, cfg, res


@pytest.mark.slow
def test_causal_track_is_within_half_a_metre_rms_of_batch(drive) -> None:
    _sim, _cfg, res = drive
    fl = res.fixed_lag
    b = res.batch.trajectory[["x", "y", "z"]].to_numpy()
    for tab in (fl.causal, fl.smoothed):
        d = np.linalg.norm(tab[["x", "y", "z"]].to_numpy() - b, axis=1)
        assert float(np.sqrt(np.mean(d ** 2))) < 0.5
    assert fl.departure["causal_rms_m"] < 0.5
    # smoothing with 5 s of future data gets closer to the batch track than the causal one
    assert fl.departure["smoothed_rms_m"] < fl.departure["causal_rms_m"]
    assert res.solution.trajectory is fl.smoothed


@pytest.mark.slow
def test_fixed_lag_dead_reckons_through_the_cut(drive) -> None:
    sim, _cfg, res = drive
    fl = res.fixed_lag
    t_rel = fl.causal.t.to_numpy() - sim.stream.t0_ns * 1e-9
    gap = (t_rel >= 60.0) & (t_rel <= 80.0)
    assert float(_truth_error(fl.causal, sim.truth)[gap].max()) < 1.0
    [g] = res.gaps
    assert g.causal_end_m is not None and g.causal_end_m < 1.5


@pytest.mark.slow
def test_latency_is_measured_per_update(drive) -> None:
    """One latency per keyframe update; how low it is is bench/bench_track.py's figure."""
    _sim, _cfg, res = drive
    lat = res.fixed_lag.latency_ms
    stats = res.fixed_lag.latency_stats()
    assert stats["updates"] == len(lat) == len(res.fixed_lag.causal) - 1
    assert np.all(np.isfinite(lat)) and np.all(lat > 0)
    assert 0 < stats["p50_ms"] <= stats["p99_ms"] <= stats["max_ms"] == float(lat.max())


def test_causal_estimate_does_not_see_the_future() -> None:
    """Cutting the log at 40 s leaves every causal estimate before the cut unchanged."""
    sim = simulate(SimOptions(duration_s=60.0, seed=42))
    cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
    cut_ns = sim.stream.t0_ns + 40 * 10**9
    short = MeasurementStream()
    for name, d in sim.stream.items():
        tab = d.table[d.table.t_ns < cut_ns].reset_index(drop=True)
        short.add(SensorData(name, d.kind, tab, d.source, units=dict(d.units)))
    full = batch_track(sim.stream, cfg, sigmas=False)
    part = batch_track(short, cfg, sigmas=False)
    # same start state for both (the initial guess uses the first seconds only)
    start = full.vg.values
    a = fixedlag.replay(full.vg, lag_s=3.0, sigmas=False, start=start).causal
    b = fixedlag.replay(part.vg, lag_s=3.0, sigmas=False, start=start).causal
    n = int(np.searchsorted(b.t.to_numpy(), b.t.iloc[-1] - 1.0))  # well before the cut
    assert np.allclose(a.t.to_numpy()[:n], b.t.to_numpy()[:n])
    pa = a[["x", "y", "z"]].to_numpy()[:n]
    pb = b[["x", "y", "z"]].to_numpy()[:n]
    assert np.max(np.abs(pa - pb)) < 1e-6


@pytest.fixture(scope="module")
def short_track():
    """A 40 s drive tracked in batch mode with its true calibration."""
    sim = simulate(SimOptions(duration_s=40.0, seed=43))
    cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
    return batch_track(sim.stream, cfg, sigmas=False)


def test_batch_fixed_lag_smoother_agrees(short_track) -> None:
    bt = short_track
    r = fixedlag.replay(bt.vg, lag_s=3.0, smoother="batch", batch=bt.solution.trajectory,
                        sigmas=False)
    assert r.departure["causal_rms_m"] < 0.5
    assert r.smoother == "batch"


def test_bad_lag_or_smoother_is_refused(short_track) -> None:
    bt = short_track
    with pytest.raises(RoamcalError, match="--lag"):
        fixedlag.replay(bt.vg, lag_s=0.0)
    with pytest.raises(RoamcalError, match="unknown smoother"):
        fixedlag.replay(bt.vg, smoother="kalman")


def test_update_factors_come_from_each_sensor_at_its_keyframe() -> None:
    import gtsam
    from gtsam.symbol_shorthand import B, X

    from roamcal.vehicle.calibrate import initial_graph

    sim = simulate(SimOptions(duration_s=20.0, seed=5))
    vg, _ = initial_graph(sim.stream, parse_config(sim.config), lambda stage, frac: None)
    ups = fixedlag.update_factors(vg)
    n = vg.n_keyframes
    assert isinstance(ups[0][0], gtsam.PriorFactorConstantBias)
    for k in range(1, n):
        first = ups[k][0]  # the IMU's factor comes first in every update
        assert isinstance(first, gtsam.CombinedImuFactor)
        assert list(first.keys())[4:] == [B(k - 1), B(k)]
    gnss = vg.gnss[0]
    gps = [(k, f) for k, fs in ups.items() for f in fs
           if isinstance(f, gtsam.GPSFactorArm | gtsam.GPSFactorArmCalib)]
    assert len(gps) == len(gnss.kidx)
    assert sorted(f.keys()[0] for _, f in gps) == sorted(X(int(k)) for k in gnss.kidx)
    assert all(f.keys()[0] == X(k) for k, f in gps)  # a fix arrives with its own keyframe
    odo = [(k, f) for k, fs in ups.items() for f in fs if isinstance(f, gtsam.BetweenFactorPose3)]
    assert odo and all(list(f.keys()) == [X(k - 1), X(k)] for k, f in odo)
    mags = [(k, f) for k, fs in ups.items() for f in fs
            if isinstance(f, gtsam.MagPoseFactorPose3)]
    assert mags and all(f.keys()[0] in (X(k - 1), X(k)) for k, f in mags)  # known by update k
