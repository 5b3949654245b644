"""Every log end and every gap: the default keyframe rate solves them all (issue 13 item 2).

Each drive is short (60–90 s) and checks convergence and a calibration within 3 of its
reported sigmas of the simulator's truth; a degenerate graph names the sensor and span.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from roamcal.config import parse_config
from roamcal.sim import SimOptions, simulate
from roamcal.stream import MeasurementStream, SensorData
from roamcal.vehicle.calibrate import calibrate, initial_graph


def _worst(sim, sol) -> tuple[str, float]:
    """Return the estimated parameter farthest from the truth, in its own sigmas."""
    worst = ("", 0.0)
    for p in sol.params:
        truth = sim.calibration["sensors"].get(p.sensor, {}).get(p.name)
        if not p.estimated or p.sigma is None or truth is None:
            continue
        z = float(np.max(np.abs(np.asarray(p.value, float) - np.asarray(truth["value"], float))
                         / np.asarray(p.sigma, float)))
        worst = max(worst, (p.key, z), key=lambda w: w[1])
    return worst


def _assert_calibrated(sim, stream: MeasurementStream | None = None) -> None:
    sol = calibrate(sim.stream if stream is None else stream, parse_config(sim.config))
    assert sol.solver.converged
    key, z = _worst(sim, sol)
    assert z < 3.0, f"{key} is {z:.1f} sigma off the truth"
    gnss = sol.residuals["gnss"]
    assert gnss.downweighted < 0.05 * len(gnss.table)


@pytest.mark.parametrize("opts", [
    pytest.param(dict(gnss_outage_s=(30.0, 45.0)), id="outage"),
    # GNSS stopping 10 s before the IMU (stage one meets GTSAM's indeterminate IMU-only tail;
    # the single solve from the guess converges)
    pytest.param(dict(gnss_outage_s=(50.0, 60.0)), id="outage-to-the-end"),
    pytest.param(dict(imu_rate_hz=10.0, gnss_rate_hz=1.0, truth_rate_hz=10.0), id="imu10-gnss1",
                 marks=pytest.mark.slow),
    pytest.param(dict(imu_rate_hz=200.0, gnss_rate_hz=10.0), id="imu200-gnss10",
                 marks=pytest.mark.slow),
    pytest.param(dict(gnss_rate_hz=0.5), id="gnss0.5"),
])
def test_default_keyframe_rate_calibrates(opts) -> None:
    _assert_calibrated(simulate(SimOptions(duration_s=60.0, seed=3, **opts)))


def test_gnss_starting_20_s_after_the_imu() -> None:
    sim = simulate(SimOptions(duration_s=90.0, seed=5, late_start_s=(("gnss", 20.0),)))
    first = (sim.stream["gnss"].t_ns[0] - sim.stream["imu"].t_ns[0]) * 1e-9
    assert first > 20.0
    _assert_calibrated(sim)


def test_last_fix_0_05_s_after_the_last_imu_sample() -> None:
    sim = simulate(SimOptions(duration_s=60.0, seed=6, early_stop_s=()))
    stream = MeasurementStream()
    last_fix = int(sim.stream["gnss"].t_ns[-1])
    for name, d in sim.stream.items():
        tab = d.table
        if name == "imu":
            tab = tab[tab.t_ns <= last_fix - 50_000_000].reset_index(drop=True)
        stream.add(SensorData(name, d.kind, pd.DataFrame(tab), d.source, units=d.units))
    assert (last_fix - stream["imu"].t_ns[-1]) * 1e-9 == pytest.approx(0.05, abs=0.011)
    _assert_calibrated(sim, stream)


def test_degenerate_message_names_the_sensor_the_span_and_what_to_change() -> None:
    sim = simulate(SimOptions(duration_s=40.0, seed=2, gnss_outage_s=(20.0, 30.0)))
    cfg = parse_config(sim.config)
    vg, _ = initial_graph(sim.stream, cfg, lambda stage, frac: None)
    k = int(np.searchsorted(vg.inputs.t_key, 25.0))
    err = vg.explain(RuntimeError(f"Indeterminant linear system detected while working near "
                                  f"variable 1 (Symbol: x{k})."))
    g = (sim.stream["gnss"].t_ns - vg.inputs.t0_ns) * 1e-9
    before, after = g[g < 20.0][-1], g[g > 30.0][0]
    t = vg.inputs.t_key[k]
    assert str(err) == (
        f"the graph is degenerate near keyframe {k} (t = {t:.1f} s into the log): gnss has no "
        f"readings from {before:.1f} s to {after:.1f} s; cut the log to the span the sensors "
        f"cover (or fill the gap), or estimate fewer parameters of gnss")
