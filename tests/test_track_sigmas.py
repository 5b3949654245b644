"""Track sigmas that cover the error: in GNSS outages, outside them, with correlated fixes."""

from __future__ import annotations

import numpy as np
import pytest

from roamcal import geometry as geo
from roamcal.config import parse_config
from roamcal.sim import SimOptions, simulate
from roamcal.stream import SensorData
from roamcal.track import track_stream, tracking_config
from roamcal.vehicle.extract import correlation_length, noise_factor

GAP = (50.0, 80.0)  # seconds from the start: a 30 s outage, about 120 m driven


def _normalised(traj, truth) -> tuple[np.ndarray, np.ndarray]:
    """Return per keyframe √(ex²/σx² + ey²/σy²) against the truth, and seconds from the start."""
    tt = truth.t_ns.to_numpy() * 1e-9
    e = np.column_stack([traj[a] - np.interp(traj.t, tt, truth[a]) for a in "xy"])
    d = np.hypot(e[:, 0] / traj.sigma_x, e[:, 1] / traj.sigma_y)
    return d.to_numpy(float), traj.t.to_numpy(float) - tt[0]


def _track(sim):
    cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
    return track_stream(sim.stream, cfg).solution


def _coverage(d: np.ndarray) -> dict[int, float]:
    """Return the fraction within 1, 2, 3 (2-D Gaussian: 39 %, 86 %, 99 %)."""
    return {k: float(np.mean(d <= k)) for k in (1, 2, 3)}


def test_white_residuals_count_once_and_correlated_ones_less() -> None:
    rng = np.random.default_rng(0)
    white = rng.standard_normal(2000)
    assert correlation_length(white) < 1.2 and noise_factor(white, 3.0) == 1.0
    assert noise_factor(2.0 * white, 0.0) == pytest.approx(2.0, rel=0.1)  # noise set too tight
    phi = 0.9  # AR(1): τ = (1 + φ) / (1 − φ) = 19 samples
    ar = np.zeros(20000)
    for i in range(1, len(ar)):
        ar[i] = phi * ar[i - 1] + np.sqrt(1 - phi ** 2) * rng.standard_normal()
    assert correlation_length(ar) == pytest.approx(19.0, rel=0.25)
    assert noise_factor(ar, 0.0) == pytest.approx(np.sqrt(19.0), rel=0.15)


def test_outage_sigmas_cover_the_error_and_grow_through_the_gap() -> None:
    d_gap, d_out = [], []
    for seed in (31, 32):
        sim = simulate(SimOptions(duration_s=120.0, seed=seed, gnss_outage_s=GAP))
        sol = _track(sim)
        assert np.all(np.asarray(sol.extras["noise_factors"]["gnss"]) == 1.0)  # white fixes
        traj = sol.trajectory
        d, t = _normalised(traj, sim.truth)
        inside = (t >= GAP[0]) & (t <= GAP[1])
        outside = (t > 10.0) & ~((t >= GAP[0] - 5.0) & (t <= GAP[1] + 5.0))
        d_gap.append(d[inside])
        d_out.append(d[outside])
        s = np.hypot(traj.sigma_x, traj.sigma_y).to_numpy(float)
        at = {x: s[np.argmin(np.abs(t - x))] for x in (GAP[0] - 10, np.mean(GAP), GAP[1] + 10)}
        assert at[np.mean(GAP)] > 1.1 * at[GAP[0] - 10]  # grows in the gap ...
        assert at[GAP[1] + 10] < at[np.mean(GAP)] / 1.1  # ... and shrinks once fixes return
        # outside the gap: the GNSS-limited value (0.3 m fixes at 5 Hz, smoothed), not inflated
        assert 0.005 < float(np.median(s[outside])) < 0.1
    gap, out = _coverage(np.concatenate(d_gap)), _coverage(np.concatenate(d_out))
    assert gap[3] >= 0.95 and gap[1] <= 0.8, gap
    assert out[3] >= 0.95 and out[1] <= 0.8, out


def _correlated_fixes(sim, sigma_m: float, tau_s: float, seed: int) -> None:
    """Add a first-order Gauss-Markov error (sigma_m, correlation time tau_s) to the fixes."""
    g = sim.stream["gnss"]
    t = g.t_ns.astype(float) * 1e-9
    rng = np.random.default_rng(seed)
    err = np.zeros((len(t), 2))
    err[0] = sigma_m * rng.standard_normal(2)
    for i in range(1, len(t)):
        phi = np.exp(-(t[i] - t[i - 1]) / tau_s)
        err[i] = phi * err[i - 1] + sigma_m * np.sqrt(1 - phi ** 2) * rng.standard_normal(2)
    datum = sim.options.datum
    tab = g.table.copy()
    enu = geo.geodetic_to_enu(tab.lat.to_numpy(), tab.lon.to_numpy(), tab.alt.to_numpy(), datum)
    enu[:, :2] += err
    lat, lon, alt = geo.enu_to_geodetic(enu, datum)
    tab["lat"], tab["lon"], tab["alt"] = lat, lon, alt
    sim.stream.sensors["gnss"] = SensorData(g.name, g.kind, tab, g.source, g.drops,
                                            list(g.warnings), dict(g.units))


@pytest.mark.slow
def test_correlated_fixes_widen_the_sigmas_toward_the_error() -> None:
    # real receivers' errors drift over seconds; the config still says 0.3 m white. One drive is
    # one draw of that drift (the whole track shares it), so this checks the sigmas widen to the
    # error's size, not a coverage over keyframes that are not independent
    white = _track(simulate(SimOptions(duration_s=150.0, seed=33, gnss_outage_s=GAP)))
    sim = simulate(SimOptions(duration_s=150.0, seed=33, gnss_outage_s=GAP))
    _correlated_fixes(sim, sigma_m=1.0, tau_s=5.0, seed=1)
    sol = _track(sim)
    f = np.asarray(sol.extras["noise_factors"]["gnss"])
    assert f[0] > 5.0  # found from the residuals: correlated over many fixes
    assert any("correlated in time" in n for n in sol.notes)
    d, t = _normalised(sol.trajectory, sim.truth)
    inside = (t >= GAP[0]) & (t <= GAP[1])
    sig = np.hypot(sol.trajectory.sigma_x, sol.trajectory.sigma_y).to_numpy(float)[inside]
    sig_white = np.hypot(white.trajectory.sigma_x, white.trajectory.sigma_y).to_numpy(float)
    assert float(np.median(sig)) > 4.0 * float(np.median(sig_white[inside]))
    assert float(np.median(d[inside])) < 5.0  # the white-noise sigmas: about 25


@pytest.mark.slow
def test_calibration_sigmas_take_correlated_fixes_at_their_effective_noise() -> None:
    """Fixes that drift (1 m, 5 s) under a 0.3 m white config: the calibration's sigmas widen
    by the fixes' effective noise, so the lever arm and the GNSS lag cover their errors (at the
    configured noise they were 3.9-6.7 and 4.9 sigmas off on this drive)."""
    from roamcal.vehicle.calibrate import calibrate

    white = simulate(SimOptions(duration_s=90.0, seed=2))
    sim = simulate(SimOptions(duration_s=90.0, seed=2))
    _correlated_fixes(sim, sigma_m=1.0, tau_s=5.0, seed=2)
    base = calibrate(white.stream, parse_config(white.config))
    sol = calibrate(sim.stream, parse_config(sim.config))
    assert not any("calibration sigmas take" in n for n in base.notes)  # white: as configured
    assert any(n.startswith("gnss: calibration sigmas take") for n in sol.notes)
    truth = sim.calibration["sensors"]["gnss"]
    for name in ("lever_arm", "time_offset"):
        p, w = sol.param("gnss", name), base.param("gnss", name)
        assert np.all(np.ravel(p.sigma)[:2] > 3.0 * np.ravel(w.sigma)[:2]), name
        err = np.ravel(p.value) - np.ravel(truth[name]["value"])
        assert np.all(np.abs(err) < 3.0 * np.ravel(p.sigma)), (name, err, p.sigma)
