"""Field-norm spread headline: raw, calibrated and sphere fit on identical reading sets."""

from __future__ import annotations

import numpy as np
import pytest
from handheld import (
    HANDHELD,
    HANDHELD_CONFIG,
    T0_NS,
    attitude_config,
    handheld_stream,
    true_calibration,
)

from roamcal import attitude as att
from roamcal.config import parse_config
from roamcal.io import load_stream
from roamcal.models import magnetometer as mag
from roamcal.pipeline import solve

DISTURBED = (40.0, 45.0)  # s: a magnet near the sensor


def _disturbed_stream() -> tuple[object, np.ndarray]:
    """Return the simulated hand-held log with a 35 uT sensor-fixed magnet in DISTURBED."""
    stream, _ = handheld_stream(disturbance=None)
    table = stream["mag"].table
    t = (table["t_ns"].to_numpy() - T0_NS) * 1e-9
    inside = (t >= DISTURBED[0]) & (t < DISTURBED[1])
    for i, axis in enumerate("xyz"):
        table.loc[inside, f"mag_{axis}"] += np.array([30.0, -16.0, 8.0])[i]
    return stream, t


@pytest.fixture(scope="module")
def simulated() -> tuple[dict[str, object], object]:
    stream, _ = _disturbed_stream()
    sol = att.calibrate_attitude(stream, attitude_config())
    return sol.extras["field_norm_spread"]["mag"], stream


def _sets_match(s: dict[str, object]) -> None:
    assert s["all"]["count"] == s["readings"]
    assert s["before"] == s["all"]["before"] and s["after"] == s["all"]["after"]
    assert 0 < s["undisturbed"]["count"] <= s["all"]["count"]
    assert s["undisturbed"]["rule"] == mag.UNDISTURBED_RULE


def test_simulated_undisturbed_spread_reaches_the_noise_and_beats_a_sphere_fit(simulated
                                                                              ) -> None:
    s, _ = simulated
    _sets_match(s)
    u = s["undisturbed"]
    # reading noise 0.3 uT on |h| 45 uT: about 0.67 % per reading
    assert s["noise_floor"] == pytest.approx(0.0067, abs=0.001)
    assert u["after"] < 1.3 * s["noise_floor"]
    assert u["after"] < u["sphere_fit"] < u["before"]  # soft iron: a sphere fit falls short
    assert u["sphere_fit"] > 3 * s["noise_floor"]
    a = s["all"]
    assert a["sphere_fit"] < a["before"] and a["after"] < a["before"]
    assert a["after"] > 5 * u["after"]  # the disturbance dominates the all-readings figure


def test_undisturbed_rule_uses_raw_readings_only_and_finds_the_magnet(simulated) -> None:
    s, stream = simulated
    data = stream["mag"]
    z = data.values("mag_x", "mag_y", "mag_z")
    t = (data.t_ns - T0_NS) * 1e-9
    fresh = mag.fresh_mask(z)
    quiet = mag.undisturbed_mask(z[fresh], t[fresh])
    assert int(quiet.sum()) == s["undisturbed"]["count"]  # no calibration result needed
    inside = (t[fresh] >= DISTURBED[0]) & (t[fresh] < DISTURBED[1])
    assert (~quiet[inside]).mean() > 0.95
    assert (~quiet[~inside]).mean() < 0.01


def test_sphere_fit_recovers_hard_iron_of_a_sphere() -> None:
    rng = np.random.default_rng(4)
    u = rng.normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    truth = true_calibration()
    z = 44.7 * u + truth["s"] + rng.normal(scale=0.3, size=u.shape)
    z[:200] += np.array([30.0, -16.0, 8.0])  # a disturbed stretch
    centre, radius = mag.fit_sphere(z, robust=True)
    assert np.allclose(centre, truth["s"], atol=0.2)
    assert radius == pytest.approx(44.7, abs=0.2)
    quiet = mag.undisturbed_mask(z)
    assert (~quiet[:200]).mean() > 0.85 and (~quiet[200:]).mean() < 0.01


@pytest.mark.slow
@pytest.mark.skipif(not HANDHELD.exists(), reason="real hand-held log absent")
def test_real_handheld_figures_on_the_same_readings() -> None:
    """The real hand-held log: 4.8 % raw over all readings, 1.2 % → 1.0 % undisturbed."""
    config = parse_config(HANDHELD_CONFIG)
    sol, _ = solve(load_stream([HANDHELD], config), config)
    s = sol.extras["field_norm_spread"]["mag"]
    _sets_match(s)
    a, u = s["all"], s["undisturbed"]
    assert a["before"] == pytest.approx(0.048, abs=0.002)
    assert a["after"] == pytest.approx(0.048, abs=0.002)  # the magnet stays in "all"
    assert a["sphere_fit"] < a["before"]
    assert 0.7 * a["count"] < u["count"] < 0.85 * a["count"]  # both disturbances left out
    assert u["before"] == pytest.approx(0.012, abs=0.002)
    assert u["after"] == pytest.approx(0.0098, abs=0.001)
    assert u["sphere_fit"] == pytest.approx(0.0092, abs=0.001)  # a sphere fit does as well
    assert s["noise_floor"] < u["after"] < u["before"]


@pytest.mark.parametrize("steel", [False, True])
def test_vehicle_graph_reports_the_same_figures(steel: bool, sim_drive) -> None:
    """A simulated drive (vehicle graph, soft iron), optionally over steel for 5 s.

    The 10 uT added to z (the field is mostly vertical) changes the norm by about 20 %; a
    norm rule cannot see a disturbance that turns the field without changing its norm.
    """
    from roamcal.vehicle.calibrate import calibrate

    sim = sim_drive(duration_s=60.0, seed=3)
    table = sim.stream["mag"].table
    t = (table["t_ns"].to_numpy() - table["t_ns"].iloc[0]) * 1e-9
    inside = (t >= 30.0) & (t < 35.0) & steel
    table.loc[inside, "mag_z"] += 10e-6
    sol = calibrate(sim.stream, parse_config(sim.config))
    s = sol.extras["field_norm_spread"]["mag"]
    _sets_match(s)
    assert s["rejected"] == 0  # the vehicle graph gates no reading
    assert sol.extras["field_norm_spread_after"] == s["after"]
    u = s["undisturbed"]
    if not steel:
        assert u["count"] == s["readings"]  # nothing is disturbed, nothing is left out
        assert u["after"] == pytest.approx(s["noise_floor"], rel=0.2)
        assert u["after"] < u["sphere_fit"] < u["before"]
    else:  # the vehicle graph fits the steel too: its calibration is spoilt, and it shows
        assert s["readings"] - inside.sum() <= u["count"] < s["readings"] - 0.9 * inside.sum()
        assert u["after"] < u["before"]
