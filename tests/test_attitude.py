"""The attitude-only graph: gyro bias/scale and hard/soft iron from IMU + magnetometer alone."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, R, S
from handheld import IMU, T0_NS, attitude_config, handheld_stream, true_calibration

from roamcal import attitude as att
from roamcal.attitude import extract, initial, prepare, solve
from roamcal.config import parse_config
from roamcal.errors import SolveError
from roamcal.stream import MeasurementStream, SensorData, SensorKind, Source


@pytest.fixture(scope="module")
def synthetic() -> tuple[object, dict[str, np.ndarray]]:
    stream, truth = handheld_stream()
    return att.calibrate_attitude(stream, attitude_config()), truth


def _within(est: np.ndarray, sigma: np.ndarray, truth: np.ndarray, tol: float) -> None:
    err = np.abs(np.asarray(est) - truth)
    assert np.all(err < tol), (est, truth)
    assert np.all(err < 3 * np.asarray(sigma) + 1e-12), (err, sigma)


def test_synthetic_calibration_recovers_truth_within_three_sigma(synthetic) -> None:
    sol, truth = synthetic
    s = sol.param("mag", "hard_iron")
    _within(s.value, s.sigma, truth["s"], 0.01 * np.linalg.norm(truth["h"]))
    m = sol.param("mag", "soft_iron")
    h = sol.param("mag", "field").value
    ratio = np.linalg.norm(h) / np.linalg.norm(truth["h"])  # scale gauge: compare M·|h|
    _within(m.value * ratio, m.sigma * ratio, truth["M"], 0.01)
    b = sol.param("imu", "gyro_bias")
    _within(b.value, b.sigma, truth["bias"], 3e-4)
    k = sol.param("imu", "gyro_scale")
    _within(k.value, k.sigma, truth["scale"], 2e-3)
    assert h[0] == pytest.approx(0.0, abs=1e-9)  # yaw gauge: field points north


def test_synthetic_field_norm_spread_drops_to_the_noise(synthetic) -> None:
    sol, _ = synthetic
    spread = sol.extras["field_norm_spread"]["mag"]
    assert spread["before"] > 0.1
    # on the readings the solve kept: reading noise 0.3 uT on |h| 45 uT, about 0.7 %
    assert spread["after_inliers"] < 0.012
    assert spread["after"] == spread["all"]["after"]  # same readings as "before"
    assert sol.extras["field_norm_spread_after"] == spread["after"]


def test_disturbance_and_held_readings_are_left_out(synthetic) -> None:
    sol, _ = synthetic
    table = sol.residuals["mag"].table
    t = (table["t_ns"].to_numpy() - T0_NS) * 1e-9
    assert len(table) == pytest.approx(6000 / 4, rel=0.01)  # only fresh readings
    inside = (t >= 40.0) & (t < 45.0)
    assert table["outlier"].to_numpy()[inside].mean() > 0.9
    assert table["outlier"].to_numpy()[~inside].mean() < 0.02
    assert any("disturbance" in n for n in sol.notes)


def test_trajectory_and_bias_series_cover_the_log(synthetic) -> None:
    sol, _ = synthetic
    traj = sol.trajectory
    assert traj["t_ns"].iloc[0] == T0_NS
    assert np.allclose(np.linalg.norm(traj[["qw", "qx", "qy", "qz"]].to_numpy(), axis=1), 1.0)
    assert traj["x"].isna().all()  # no position source
    # one gyro-bias node per interval of the 60 s log, stamped at the interval's middle
    step = att.AttitudeOptions().bias_interval_s
    n = math.ceil(60.0 / step)
    assert sol.bias_series["t"].to_numpy() - T0_NS * 1e-9 == pytest.approx(
        (np.arange(n) + 0.5) * step, abs=1e-3)


def test_imu_only_log_still_gives_gyro_bias() -> None:
    stream, truth = handheld_stream(duration=40.0, with_mag=False)
    sol = att.calibrate_attitude(stream, parse_config({"sensors": {"imu": IMU}}))
    b = sol.param("imu", "gyro_bias")
    assert np.all(np.abs(b.value - truth["bias"]) < 1e-3)
    assert any("yaw pinned" in n for n in sol.notes)


def test_too_short_log_is_a_clear_error() -> None:
    stream, _ = handheld_stream(duration=2.0)
    with pytest.raises(SolveError, match="at least"):
        att.calibrate_attitude(stream, attitude_config())


def test_field_neither_estimated_nor_given_is_estimated_with_a_note() -> None:
    stream, truth = handheld_stream(duration=30.0)
    sol = att.calibrate_attitude(stream, attitude_config(estimate=["hard_iron", "soft_iron"]))
    h = sol.param("mag", "field")
    assert h.estimated
    assert any("mag.field: estimated although estimate: does not list it" in n
               for n in sol.notes)
    s = sol.param("mag", "hard_iron")
    _within(s.value, s.sigma, truth["s"], 0.01 * np.linalg.norm(truth["h"]))
    assert np.linalg.norm(h.value) * np.linalg.norm(sol.param("mag", "soft_iron").value[0]) \
        == pytest.approx(np.linalg.norm(truth["h"]) * np.linalg.norm(truth["M"][0]), rel=0.01)


def test_gyro_preintegration_jacobians_match_numerical_derivatives() -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.008, 0.012, 300))
    w = rng.normal(scale=1.0, size=(300, 3))
    t_kf = np.linspace(t[0], t[-1], 12)
    seg = (np.arange(11) >= 6).astype(int)
    bias = np.array([[0.01, 0.02, -0.01], [0.015, 0.02, -0.012]])
    pre = att.preintegrate(t, w, t_kf, bias[seg], np.array([1.0, 1.05, 0.98]))
    graph = gtsam.NonlinearFactorGraph()
    att.add_gyro_factors(graph, pre, seg, 1e-3, S(0), chunk=5)
    values = gtsam.Values()
    for k in range(12):
        values.insert(R(k), gtsam.Rot3.Expmap(rng.normal(size=3)))
    values.insert(B(0), bias[0] + 0.001)
    values.insert(B(1), bias[1] - 0.002)
    values.insert(S(0), np.array([1.01, 1.04, 0.99]))
    for i in range(graph.size()):
        factor = graph.at(i)
        a_full, _ = factor.linearize(values).jacobian()
        for j, key in enumerate(factor.keys()):
            cols = []
            for d in range(3):
                errs = []
                for sign in (1.0, -1.0):
                    delta = np.zeros(3)
                    delta[d] = sign * 1e-6
                    probe = gtsam.VectorValues()
                    probe.insert(key, delta)
                    errs.append(factor.unwhitenedError(values.retract(probe)))
                cols.append((errs[0] - errs[1]) / 2e-6)
            np.testing.assert_allclose(a_full[:, 3 * j:3 * j + 3], np.column_stack(cols),
                                       atol=1e-3 * np.abs(cols).max() + 1e-6)


def test_preintegration_matches_sequential_rotations() -> None:
    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.008, 0.012, 200))
    w = rng.normal(size=(200, 3))
    t_kf = np.array([t[0], t[57] + 0.003, t[-1]])  # a keyframe between samples
    pre = att.preintegrate(t, w, t_kf, np.zeros((2, 3)), np.ones(3))
    rot = gtsam.Rot3()
    for j in range(57):
        rot = rot.compose(gtsam.Rot3.Expmap(w[j] * (t[j + 1] - t[j])))
    rot = rot.compose(gtsam.Rot3.Expmap(w[57] * 0.003))
    np.testing.assert_allclose(pre.d_r[0], rot.matrix(), atol=1e-9)


@pytest.mark.slow
def test_two_magnetometers_share_one_world() -> None:
    stream, _ = handheld_stream(duration=40.0, disturbance=None)
    second = stream["mag"].table.copy()
    cols = ["mag_x", "mag_y", "mag_z"]
    second[cols] = second[cols] * 0.9 + 3.0  # same field seen at 0.9 gain, 3 uT offset
    stream.add(SensorData("mag2", SensorKind.MAGNETOMETER, second, Source("b.csv"),
                          units={"mag": "uT"}))
    est = ["hard_iron", "soft_iron", "field"]
    cfg = parse_config({"sensors": {"imu": IMU,
                                    "mag": {"kind": "magnetometer", "estimate": est},
                                    "mag2": {"kind": "magnetometer", "estimate": est}}})
    sol = att.calibrate_attitude(stream, cfg)
    s1, s2 = sol.param("mag", "hard_iron").value, sol.param("mag2", "hard_iron").value
    np.testing.assert_allclose(s2, 0.9 * s1 + 3.0, atol=0.05)
    h1, h2 = sol.param("mag", "field").value, sol.param("mag2", "field").value
    np.testing.assert_allclose(h2 / np.linalg.norm(h2), h1 / np.linalg.norm(h1), atol=1e-3)


def test_gyro_scale_is_estimated_only_when_listed() -> None:
    """`estimate:` decides: without gyro_scale there, the configured value is held and reported."""
    stream, _ = handheld_stream(duration=30.0, with_mag=False)
    held = [1.01, 0.99, 1.0]
    cfg = parse_config({"sensors": {"imu": {"kind": "imu", "estimate": ["gyro_bias"],
                                            "params": {"gyro_scale": held}}}})
    p = att.calibrate_attitude(stream, cfg).param("imu", "gyro_scale")
    assert p.estimated is False and p.sigma is None and np.allclose(p.value, held)
    free = att.calibrate_attitude(stream, parse_config({"sensors": {"imu": IMU}}))
    assert free.param("imu", "gyro_scale").estimated is True


# --- the stages one by one -----------------------------------------------------------------

DISTURBED = (25.0, 30.0)  # s: a magnet near the sensor in the stages' log


def _quiet(stage: str, fraction: float | None) -> None:
    """Progress hook that ignores every report."""


@pytest.fixture(scope="module")
def stages_log() -> MeasurementStream:
    """Simulate the stages' 40 s log, a magnet near the sensor in DISTURBED."""
    return handheld_stream(duration=40.0, disturbance=DISTURBED)[0]


@pytest.fixture(scope="module")
def stages(stages_log: MeasurementStream
           ) -> tuple[prepare.Inputs, solve.StageOne, initial.MagStart, solve.PassState]:
    """Prepare the stages' log and run it up to the state before the first full pass."""
    inputs = prepare.prepare(stages_log, attitude_config(), att.AttitudeOptions())
    one = solve.stage_one(inputs, _quiet)
    start = initial.start_mags(inputs.imu, inputs.mags, rotations=one.values,
                               nominal=one.nominal, options=inputs.options)
    return inputs, one, start, solve.first_state(inputs, one, start)


def _snapshot(state: solve.PassState) -> tuple[np.ndarray, ...]:
    """Return copies of what a later stage could change in a state."""
    rots = np.array([state.values.atRot3(R(k)).matrix() for k in range(0, 400, 37)])
    return (rots, np.array(state.nominal.biases), np.array(state.nominal.scale),
            *(np.array(g.keep) for g in state.gates), np.array([g.sigma for g in state.gates]))


def test_prepared_inputs_are_read_only_and_note_the_held_readings(stages, stages_log) -> None:
    inputs, _, _, _ = stages
    m = inputs.mags[0]
    assert len(m.z) == pytest.approx(4000 / 4, rel=0.01)  # sample and hold: fresh readings only
    assert any("repeat the previous one" in n for n in inputs.notes)
    for array in (inputs.imu.t, inputs.imu.gyro, inputs.imu.t_kf, m.z, m.t):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        inputs.imu.scale = np.ones(3)  # type: ignore[misc]
    assert att.check_inputs(stages_log, attitude_config()) == list(inputs.notes)


def test_stage_one_gives_gyro_bias_and_tilt_before_any_magnetometer(stages) -> None:
    _, one, start, _ = stages
    truth = true_calibration()
    assert np.all(np.abs(one.nominal.biases - truth["bias"]) < 1e-3)
    assert one.scale_sigma is not None and np.all(one.scale_sigma < 0.05)
    assert not one.values.exists(start.mags[0].params.hard_iron_key)
    assert any("still periods" in n for n in one.notes)


def test_initial_guess_is_the_better_of_config_and_ellipsoid_fit(stages) -> None:
    _, _, start, _ = stages
    truth = true_calibration()
    guess = start.mags[0]
    assert np.linalg.norm(guess.hard_iron - truth["s"]) < 2.0  # uT, from 0 configured
    assert abs(guess.field[0]) < 0.01 * guess.field_norm  # the world turned: field points north
    assert np.linalg.norm(guess.field) == pytest.approx(guess.field_norm)


def test_first_gates_already_leave_the_magnet_out(stages) -> None:
    inputs, _, _, state = stages
    t = inputs.mags[0].t
    keep = state.gates[0].keep
    inside = (t >= DISTURBED[0]) & (t < DISTURBED[1])
    assert (~keep[inside]).mean() > 0.9 and (~keep[~inside]).mean() < 0.02
    assert state.built is None and state.passes == 0


def test_full_pass_is_a_function_of_its_state_and_leaves_it_unchanged(stages) -> None:
    inputs, _, start, state = stages
    before = _snapshot(state)
    first = solve.full_pass(inputs, start, state, _quiet)
    again = solve.full_pass(inputs, start, state, _quiet)
    for a, b in zip(before, _snapshot(state), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(_snapshot(first), _snapshot(again), strict=True):
        np.testing.assert_array_equal(a, b)
    assert first.passes == 1 and first.iterations > state.iterations
    assert first.built is not None  # the full graph: the magnetometer's factors are in it
    keys = first.built.graph.keys()
    assert start.mags[0].params.hard_iron_key in keys


def test_regating_loop_keeps_the_disturbed_stretch_out_and_settles(stages) -> None:
    inputs, _, _, _ = stages
    seen: list[str] = []
    solved = solve.solve(inputs, lambda stage, fraction: seen.append(stage))
    assert solved.settled and 1 <= solved.passes < inputs.options.max_passes
    assert seen == ["gyro and gravity",
                    *(f"full attitude graph, pass {n + 1}" for n in range(solved.passes))]
    t = inputs.mags[0].t
    keep = solved.gates[0].keep
    inside = (t >= DISTURBED[0]) & (t < DISTURBED[1])
    assert (~keep[inside]).mean() > 0.9 and (~keep[~inside]).mean() < 0.02
    # the reading sigma is re-estimated from the residuals: the simulated noise is 0.3 uT
    assert solved.gates[0].sigma == pytest.approx(0.3, rel=0.15)
    sol = extract.extract(inputs, solved)
    assert sol.residuals["mag"].table["outlier"].to_numpy().tolist() == (~keep).tolist()
    assert np.array_equal(sol.param("imu", "gyro_scale").value, solved.nominal.scale)


def test_no_passes_still_assesses_the_estimate_on_a_full_graph(stages) -> None:
    inputs, _, start, _ = stages
    solved = solve.solve(dataclasses.replace(
        inputs, options=dataclasses.replace(inputs.options, max_passes=0)))
    assert solved.passes == 0 and not solved.settled
    keys = solved.built.graph.keys()
    assert start.mags[0].params.hard_iron_key in keys  # the full graph, not stage one's
    assert solved.initial is solved.values  # nothing solved after the initial guess
