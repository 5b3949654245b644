"""The vehicle graph: keyframes at fix times, factor counts, degenerate logs, mag Jacobians."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from roamcal import geometry as geo
from roamcal.config import parse_config
from roamcal.errors import SolveError
from roamcal.models.magnetometer import MagSensor
from roamcal.sim import SimOptions, simulate
from roamcal.stream import MeasurementStream, SensorData, SensorKind, Source
from roamcal.vehicle.calibrate import calibrate
from roamcal.vehicle.graph import build
from roamcal.vehicle.initial import initial_guess, start
from roamcal.vehicle.inputs import keyframe_times, prepare


@pytest.fixture(scope="module")
def short():
    """A 40 s drive with stamps on time and time_offset not estimated: each fix is then one
    GPSFactorArmCalib at its own keyframe (time offsets have their own tests)."""
    res = simulate(SimOptions(duration_s=40.0, seed=2, gnss_lag_s=0.0, wheel_lag_s=0.0))
    for entry in res.config["sensors"].values():
        entry["estimate"] = [p for p in entry["estimate"] if p != "time_offset"]
    return res


def test_keyframes_include_every_fix_and_respect_the_rate() -> None:
    fixes = np.array([0.05, 0.45, 0.85, 3.0])
    t = keyframe_times([fixes], 0.0, 3.2, 10.0)
    assert np.all(np.isin(fixes, t))
    assert np.max(np.diff(t)) <= 0.1 + 1e-9
    assert t[0] <= 0.05 and t[-1] == 3.2  # span ends are keyframes unless a fix is near


def test_graph_has_one_imu_factor_per_interval_and_one_gps_factor_per_fix(short) -> None:
    vg = _graph(short)
    inp = vg.inputs
    n = vg.n_keyframes
    n_fix = len(inp.gnss[0].t_s)
    # IMU factors + bias prior + GPS factors + lever prior + calibration prior + standstill
    still = sum(len(v) for v in vg.handles.get("standstill", {}).values())
    assert still > 0  # the standing start: ZUPT/ZARU
    assert vg.nonlinear.size() == (n - 1) + 1 + n_fix + 1 + 1 + still
    kidx = vg.gnss[0].kidx
    assert np.allclose(inp.t_key[kidx], inp.gnss[0].t_s, atol=2e-3)
    names = {f"{e.sensor}.{e.param}" for e in vg.layout.entries}
    assert names == {"wheels.k_speed", "wheels.k_steer", "wheels.steer_offset",
                     "mag.hard_iron", "mag.soft_iron"}


def _graph(short):
    guess = start(prepare(short.stream, parse_config(short.config)))
    return build(guess.inputs, guess.rot, guess.pos, guess.vel, gyro_bias=guess.gyro_bias,
                 accel_bias=guess.accel_bias)


def test_initial_guess_is_close_to_truth(short) -> None:
    inp = prepare(short.stream, parse_config(short.config))
    guess = initial_guess(inp)
    tr = short.truth
    t = (tr.t_ns.to_numpy() - inp.t0_ns) * 1e-9
    pos = np.column_stack([np.interp(inp.t_key, t, tr[a]) for a in "xyz"])
    assert np.median(np.linalg.norm(guess.pos - pos, axis=1)) < 1.0
    q = np.column_stack([np.interp(inp.t_key, t, tr[a]) for a in ("qw", "qx", "qy", "qz")])
    yaw_true = np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]),
                          1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))
    yaw = geo.matrix_to_rpy(guess.rot)[:, 2]
    err = np.angle(np.exp(1j * (yaw - yaw_true)))
    assert np.median(np.abs(err)) < np.radians(5)


def test_magnetometer_rows_jacobians_match_numerical(short) -> None:
    vg = _graph(short)
    mag = next(s for s in vg.sensors if isinstance(s, MagSensor))
    sel = slice(0, 40)
    sub = replace(mag, t_s=mag.t_s[sel], z=mag.z[sel], interval=mag.interval[sel],
                  frac=mag.frac[sel], turn=mag.turn[sel], turn_end=mag.turn_end[sel],
                  r_bs=geo.rpy_to_matrix(np.array([0.1, 0.2, -0.3])))
    c = np.asarray(vg.layout.initial)
    rot, pos = vg.frame.rot, vg.state(vg.values).pos
    rows = sub.rows(rot, pos, c)
    h = 1e-7
    for j in range(len(c)):
        dc = np.zeros_like(c)
        dc[j] = h * max(1.0, abs(c[j]))
        num = (sub.rows(rot, pos, c + dc).e - sub.rows(rot, pos, c - dc).e) / (2 * dc[j])
        assert np.allclose(rows.jc[:, :, j], num, rtol=1e-5, atol=1e-3 * np.abs(num).max())
    k = int(sub.interval[5])
    for i in range(3):
        d = np.zeros(3)
        d[i] = 1e-6
        rp, rm = rot.copy(), rot.copy()
        rp[k] = rot[k] @ geo.so3_exp(d)
        rm[k] = rot[k] @ geo.so3_exp(-d)
        num = (sub.rows(rp, pos, c).e - sub.rows(rm, pos, c).e) / 2e-6
        at = sub.interval == k
        assert np.allclose(rows.jx0[at, :, i], num[at], rtol=1e-4, atol=1e-3)


def _cut(stream: MeasurementStream, keep: dict[str, slice | None]) -> MeasurementStream:
    out = MeasurementStream()
    for name, d in stream.items():
        if name in keep and keep[name] is None:
            continue
        tab = d.table.iloc[keep[name]] if name in keep else d.table
        out.add(SensorData(name, d.kind, tab.reset_index(drop=True), d.source, units=d.units))
    return out


def test_degenerate_logs_end_with_a_clear_solve_error(short) -> None:
    cfg = parse_config(short.config)
    with pytest.raises(SolveError, match="at least 10 s"):
        calibrate(_cut(short.stream, {n: slice(0, 300) for n in short.stream}), cfg)
    with pytest.raises(SolveError, match=r"no fixes left|no usable readings"):
        calibrate(_cut(short.stream, {"gnss": slice(0, 0)}), cfg)
    only = {"sensors": {"gnss": short.config["sensors"]["gnss"]}}
    with pytest.raises(SolveError, match="no IMU"):
        calibrate(short.stream, parse_config(only))
    # the vehicle standing still for the whole log (first seconds of the simulation)
    still = simulate(SimOptions(duration_s=30.0, still_s=28.5, seed=4))
    with pytest.raises(SolveError, match="barely moves"):
        calibrate(still.stream, parse_config(still.config))


def test_gnss_jump_is_downweighted_not_followed(short) -> None:
    stream = _cut(short.stream, {})
    tab = stream["gnss"].table.copy()
    tab.loc[100:104, "lat"] += 0.02  # ~2 km north for one second
    stream.sensors["gnss"] = SensorData("gnss", SensorKind.GNSS, tab, Source("test"),
                                        units=stream["gnss"].units)
    cfg = dict(short.config)
    cfg["sensors"] = {k: v for k, v in short.config["sensors"].items() if k != "mag"}
    sol = calibrate(stream, parse_config(cfg))
    res = sol.residuals["gnss"]
    assert res.downweighted >= 5
    assert bool(res.table["downweighted"].iloc[100:105].all())
    t = sol.trajectory
    truth = short.truth
    tt = truth.t_ns.to_numpy() * 1e-9
    err = np.hypot(t.x - np.interp(t.t, tt, truth.x), t.y - np.interp(t.t, tt, truth.y))
    assert float(np.max(err)) < 1.0
    # one pose per keyframe, in time order, within a keyframe step of the log's start and end
    assert len(t) == sol.solver.n_keyframes and np.all(np.diff(t.t_ns.to_numpy()) > 0)
    step_ns = 100_000_000
    assert t.t_ns.iloc[0] - stream.t0_ns < step_ns and stream.t1_ns - t.t_ns.iloc[-1] < step_ns


def test_factor_handles_name_each_sensors_own_factors(short) -> None:
    import gtsam

    vg = _graph(short)
    kinds = {"preintegration": gtsam.CombinedImuFactor, "bias_prior": gtsam.PriorFactorConstantBias,
             "fixes": gtsam.GPSFactorArmCalib, "lever_prior": gtsam.PriorFactorPoint3,
             "prior": gtsam.PriorFactorVector, "zupt": gtsam.PriorFactorVector,
             "zaru": gtsam.BetweenFactorPose3}
    seen: list[int] = []
    for sensor, roles in vg.handles.items():
        for role, idx in roles.items():
            assert all(isinstance(vg.nonlinear.at(i), kinds[role]) for i in idx), (sensor, role)
            seen.extend(idx)
    assert sorted(seen) == list(range(vg.nonlinear.size()))  # every factor has one owner
    gnss = vg.gnss[0]
    keys = {vg.nonlinear.at(i).keys()[0] for i in vg.handles[gnss.name]["fixes"]}
    assert keys == {gtsam.symbol_shorthand.X(int(k)) for k in gnss.kidx}
    # residuals come from the sensor's own handles, not from the factors' order in the graph
    state = vg.state(vg.values)
    before = vg.imu.residuals(state).table["preintegration"].to_numpy()
    moved = {name: {role: list(idx) for role, idx in roles.items()}
             for name, roles in vg.handles.items()}
    graph = gtsam.NonlinearFactorGraph()
    order = [i for roles in reversed(list(moved.values())) for idx in roles.values() for i in idx]
    where = {}
    for new, old in enumerate(order):
        graph.add(vg.nonlinear.at(old))
        where[old] = new
    handles = {name: {role: [where[i] for i in idx] for role, idx in roles.items()}
               for name, roles in moved.items()}
    shuffled = replace(state, graph=graph, handles=handles)
    assert np.array_equal(vg.imu.residuals(shuffled).table["preintegration"].to_numpy(), before)
    assert np.allclose(before, np.sqrt(2.0 * np.array(
        [vg.nonlinear.at(i).error(vg.values) for i in vg.handles[vg.imu.name]["preintegration"]])
        / 15.0))


def test_levenberg_marquardt_lowers_the_cost_and_stops(short) -> None:
    from roamcal.vehicle.lm import levenberg_marquardt, total_error

    vg = _graph(short)
    one = levenberg_marquardt(vg, max_iterations=1)
    assert one.iterations == 1 and one.final_error < one.initial_error
    res = levenberg_marquardt(vg, max_iterations=50)
    assert res.converged and res.final_error <= one.final_error
    assert res.final_error == pytest.approx(total_error(vg, res.values), rel=1e-12)
    accepted = [err for _, err, _, ok in res.trace if ok]
    assert accepted == sorted(accepted, reverse=True)  # accepted steps never raise the cost
    # the system the marginals use: every factor, linearised at the solution (no step left)
    assert res.linear.size() >= vg.nonlinear.size()
    assert np.abs(res.linear.optimize(vg.ordering).vector()).max() < 1e-3


def test_mounting_profile_steps_back_toward_the_solved_rotation(short) -> None:
    from roamcal.vehicle.lm import levenberg_marquardt
    from roamcal.vehicle.mounting import profile_round, resolve

    vg = _graph(short)
    res = levenberg_marquardt(vg, max_iterations=50)
    r0 = vg.inputs.imu.r_bs
    off = np.radians(1.0)
    vg1, res1 = resolve(vg, res.values, geo.so3_exp(np.array([0.0, 0.0, off])) @ r0,
                        iterations=10)
    assert not np.allclose(vg1.inputs.imu.r_bs, r0) and np.array_equal(vg.inputs.imu.r_bs, r0)
    assert res1.final_error > res.final_error  # the solved rotation fits better
    step, sigma = profile_round(vg1, res1)
    assert step[2] == pytest.approx(-off, abs=np.radians(0.3))
    assert sigma[2] < np.radians(0.5)
