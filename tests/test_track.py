"""roamcal track: batch smoothing with a known calibration, GNSS outages, outputs, mismatches."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from click.testing import CliRunner

from roamcal.cli import cli
from roamcal.config import load_config, parse_config
from roamcal.io import load_stream
from roamcal.report.calibration import calibration_doc
from roamcal.sim import SimOptions, simulate
from roamcal.track import (
    TrackError,
    TrackOptions,
    parse_windows,
    track_stream,
    tracking_config,
)
from roamcal.vehicle.calibrate import calibrate


def _error(traj, truth) -> np.ndarray:
    """Return per-keyframe 3-D position error against the simulator's truth."""
    tt = truth.t_ns.to_numpy() * 1e-9
    e = np.column_stack([traj[a] - np.interp(traj.t, tt, truth[a]) for a in "xyz"])
    return np.linalg.norm(e, axis=1)


@pytest.fixture(scope="module")
def estimated_calibration() -> dict:
    """A calibration estimated by roamcal calibrate on another drive (10 % off start)."""
    sim = simulate(SimOptions(duration_s=180.0, seed=11))
    cfg = parse_config(sim.config)
    return calibration_doc(calibrate(sim.stream, cfg), config=cfg)


def test_batch_track_with_true_calibration_is_accurate() -> None:
    sim = simulate(SimOptions(duration_s=90.0, seed=21))
    cfg, skipped = tracking_config(parse_config(sim.config), sim.calibration)
    assert skipped == []
    res = track_stream(sim.stream, cfg)
    err = _error(res.solution.trajectory, sim.truth)
    assert float(np.sqrt(np.mean(err ** 2))) < 0.15
    sig = res.solution.trajectory[["sigma_x", "sigma_y", "sigma_z"]].to_numpy()
    assert np.all(np.isfinite(sig)) and np.all(sig > 0) and np.all(sig < 0.5)


@pytest.mark.slow
def test_calibration_is_held_fixed_but_biases_are_tracked(estimated_calibration) -> None:
    sim = simulate(SimOptions(duration_s=90.0, seed=22))
    cfg, _ = tracking_config(parse_config(sim.config), estimated_calibration)
    assert cfg.sensors["wheels"].estimate == () and cfg.sensors["gnss"].estimate == ()
    assert set(cfg.sensors["imu"].estimate) == {"gyro_bias", "accel_bias"}
    res = track_stream(sim.stream, cfg)
    sol = res.solution
    want = estimated_calibration["sensors"]["wheels"]["k_speed"]["value"]
    assert float(sol.param("wheels", "k_speed").value) == pytest.approx(want, rel=1e-12)
    assert not sol.param("wheels", "k_speed").estimated
    bias = sol.bias_series[["gyro_bias_x", "gyro_bias_y", "gyro_bias_z"]].to_numpy()
    assert np.ptp(bias, axis=0).max() > 0  # a time-varying state, not one constant
    err = _error(sol.trajectory, sim.truth)
    assert float(np.sqrt(np.mean(err ** 2))) < 0.15
    horiz = sol.trajectory[["x", "y"]].to_numpy() - np.column_stack(
        [np.interp(sol.trajectory.t, sim.truth.t_ns * 1e-9, sim.truth[a]) for a in "xy"])
    assert float(np.sqrt(np.mean(np.sum(horiz ** 2, axis=1)))) < 0.1


def test_refine_moves_the_calibration_from_the_file() -> None:
    sim = simulate(SimOptions(duration_s=90.0, seed=23))
    cal = json.loads(json.dumps(sim.calibration))
    true_k = cal["sensors"]["wheels"]["k_speed"]["value"]
    cal["sensors"]["wheels"]["k_speed"]["value"] = true_k * 1.05
    base = parse_config(sim.config)
    fixed, _ = tracking_config(base, cal)
    refined, _ = tracking_config(base, cal, refine=True)
    assert "k_speed" in refined.sensors["wheels"].estimate
    sol = track_stream(sim.stream, refined, TrackOptions(refine=True, sigmas=False)).solution
    assert abs(float(sol.param("wheels", "k_speed").value) - true_k) < 0.005 * true_k
    held = track_stream(sim.stream, fixed, TrackOptions(sigmas=False)).solution
    assert float(held.param("wheels", "k_speed").value) == pytest.approx(true_k * 1.05)


@pytest.mark.slow
def test_thirty_second_outage_in_five_minute_drive_stays_within_a_metre(
        estimated_calibration) -> None:
    """A real gap in the log (no fixes 135-165 s): dead reckoning on odometry + IMU."""
    sim = simulate(SimOptions(duration_s=300.0, seed=12, gnss_outage_s=(135.0, 165.0)))
    cfg, _ = tracking_config(parse_config(sim.config), estimated_calibration)
    res = track_stream(sim.stream, cfg)
    traj = res.solution.trajectory
    err = _error(traj, sim.truth)
    rel = traj.t.to_numpy() - sim.truth.t_ns.iloc[0] * 1e-9
    gap = (rel >= 135.0) & (rel <= 165.0)
    assert gap.sum() > 250
    assert float(err[gap].max()) < 1.0
    [g] = res.gaps
    assert not g.cut and g.duration_s == pytest.approx(30.0, abs=0.5)
    assert g.distance_m > 30.0
    s = np.hypot(traj.sigma_x, traj.sigma_y).to_numpy()
    assert g.max_sigma_m == pytest.approx(float(s[gap].max()))
    # dead reckoning alone (no fix at the gap's end) lands within 2 m of the next fix
    assert g.dead_reckoning_m is not None and g.dead_reckoning_m < 2.0


def test_drop_gnss_reports_drift_against_held_out_fixes() -> None:
    sim = simulate(SimOptions(duration_s=120.0, seed=24))
    cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
    res = track_stream(sim.stream, cfg, TrackOptions(drop_gnss=((50.0, 80.0),), sigmas=False))
    [g] = res.gaps
    assert g.cut and (g.t0_s, g.t1_s) == (50.0, 80.0)
    gnss = sim.stream["gnss"]
    rel = (gnss.t_ns - sim.stream.t0_ns) * 1e-9
    assert g.held_out == int(np.count_nonzero((rel >= 50.0) & (rel < 80.0)))
    assert len(res.stream["gnss"]) == len(gnss) - g.held_out
    # the held-out fixes have 0.3 m noise per axis: the error against them is about that
    assert 0.2 < g.rms_m < 0.7 and g.max_m < 1.5
    traj = res.solution.trajectory
    err = _error(traj, sim.truth)
    t_rel = traj.t.to_numpy() - sim.stream.t0_ns * 1e-9
    assert float(err[(t_rel >= 50.0) & (t_rel <= 80.0)].max()) < 0.5


def _horizontal_error(traj, truth, t0: float, t1: float) -> np.ndarray:
    """Return the horizontal base-position error against truth at keyframes in [t0, t1]."""
    tt = truth.t_ns.to_numpy() * 1e-9
    t = traj.t.to_numpy()
    inside = (t >= t0) & (t <= t1)
    return np.hypot(*(traj[a].to_numpy()[inside] - np.interp(t[inside], tt, truth[a])
                      for a in "xy"))


def test_drop_gnss_drift_stands_beside_the_fixes_noise_and_the_full_batch_track() -> None:
    """The held-out figure is mostly fix noise; the full-batch figure is the drift truth shows."""
    sim = simulate(SimOptions(duration_s=60.0, seed=31))
    cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
    res = track_stream(sim.stream, cfg, TrackOptions(drop_gnss=((20.0, 35.0),), sigmas=False))
    [g] = res.gaps
    noise_h = 0.3 * np.sqrt(2.0)  # the simulator's 0.3 m per axis, horizontally
    assert g.fix_sigma_m == pytest.approx(noise_h, rel=0.02)
    assert g.fix_residual_rms_m == pytest.approx(noise_h, rel=0.2)
    assert g.rms_m == pytest.approx(g.fix_residual_rms_m, rel=0.3)  # explained by the noise
    t0 = sim.stream.t0_ns * 1e-9
    err = _horizontal_error(res.solution.trajectory, sim.truth, t0 + 20.0, t0 + 35.0)
    assert float(err.max()) < 0.1
    assert g.full_max_m == pytest.approx(float(err.max()), abs=0.03)
    assert g.full_rms_m == pytest.approx(float(np.sqrt(np.mean(err ** 2))), abs=0.03)
    assert g.full_end_m == pytest.approx(float(err[-1]), abs=0.03)
    assert g.full_max_m < 0.25 * g.rms_m
    assert res.full is not None and len(res.full.trajectory) == len(res.solution.trajectory)


@pytest.mark.parametrize("text", ["10", "a:b", "20:10", "-1:5", "1:2:3"])
def test_bad_drop_window_is_refused(text: str) -> None:
    with pytest.raises(TrackError, match="--drop-gnss"):
        parse_windows([text])


# ----------------------------------------------------------------------------- mismatches


@pytest.fixture()
def configs(sim_drive) -> tuple[dict, dict]:
    """Return a 30 s drive's config and true calibration (each test its own copies)."""
    sim = sim_drive(duration_s=30.0, seed=5)
    return sim.config, sim.calibration


def test_calibrated_sensor_missing_from_the_config_is_named(configs) -> None:
    cfg, cal = configs
    cfg = {**cfg, "sensors": {k: v for k, v in cfg["sensors"].items() if k != "mag"}}
    with pytest.raises(TrackError, match=r"calibrated sensor\(s\) mag are not in the config"):
        tracking_config(parse_config(cfg), cal)


def test_sensor_new_to_the_calibration_is_named(configs) -> None:
    cfg, cal = configs
    cal = {**cal, "sensors": {k: v for k, v in cal["sensors"].items() if k != "wheels"}}
    with pytest.raises(TrackError, match=r"wheels \(ackermann.*not in the calibration.*--refine"):
        tracking_config(parse_config(cfg), cal)
    refined, _ = tracking_config(parse_config(cfg), cal, refine=True)  # --refine estimates it
    assert "k_speed" in refined.sensors["wheels"].estimate


def test_kind_mismatch_and_nothing_shared_are_refused(configs) -> None:
    cfg, cal = configs
    cal2 = json.loads(json.dumps(cal))
    cal2["sensors"]["wheels"]["kind"] = "diff_drive"
    with pytest.raises(TrackError, match="'wheels' is diff_drive in the calibration but "
                                         "ackermann"):
        tracking_config(parse_config(cfg), cal2)
    other = {"sensors": {"left_cam": {"kind": "pose", "x": {"value": 1}}}}
    with pytest.raises(TrackError, match="share none"):
        tracking_config(parse_config(cfg), other)


# ----------------------------------------------------------------------------- CLI and files


def _run(args: list[str]):
    return CliRunner().invoke(cli, args, catch_exceptions=True)


@pytest.fixture(scope="module")
def tracked(drive_40s: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """Run ``roamcal track`` on the drive with its true calibration, fixes cut 20-35 s.

    Returns the output folder and what the command printed.
    """
    out = tmp_path_factory.mktemp("tracked") / "track"
    r = _run(["track", str(drive_40s / "drive.mcap"), "--calibration",
              str(drive_40s / "truth.yaml"), "--config", str(drive_40s / "config.yaml"),
              "--out", str(out), "--drop-gnss", "20:35"])
    assert r.exit_code == 0, r.output
    return out, r.output


def test_cli_track_writes_files_evo_and_kml_readers_accept(drive_40s: Path, tracked) -> None:
    out, output = tracked
    assert "GNSS cut gnss 20.0-35.0 s" in output
    traj = pd.read_csv(out / "trajectory.csv")
    assert list(traj.columns) == ["t", "x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz",
                                  "lat", "lon", "alt", "sigma_x", "sigma_y", "sigma_z"]
    evo = pytest.importorskip("evo.tools.file_interface")
    tum = evo.read_tum_trajectory_file(str(out / "trajectory.tum"))
    assert tum.num_poses == len(traj)
    assert np.allclose(tum.positions_xyz, traj[["x", "y", "z"]].to_numpy(), atol=1e-6)
    from lxml import etree

    root = etree.parse(str(out / "trajectory.kml")).getroot()
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    assert root.tag == "{http://www.opengis.net/kml/2.2}kml"
    line = root.find(".//k:LineString/k:coordinates", ns).text.split()
    assert len(line) == len(traj)
    lon, lat, _alt = map(float, line[0].split(","))
    assert (lat, lon) == pytest.approx((traj.lat[0], traj.lon[0]), abs=1e-7)
    assert root.findall(".//k:Placemark/k:TimeStamp/k:when", ns)
    # config.used.yaml: the config with the calibration's values, nothing but biases estimated
    used = load_config(out / "config.used.yaml")
    truth = yaml.safe_load((drive_40s / "truth.yaml").read_text())["sensors"]
    assert used.sensors["wheels"].param("k_speed") == truth["wheels"]["k_speed"]["value"]
    assert used.sensors["gnss"].param("lever_arm") == truth["gnss"]["lever_arm"]["value"]
    assert {n: s.estimate for n, s in used.sensors.items()} == {
        "imu": ("gyro_bias", "accel_bias"), "gnss": (), "mag": (), "wheels": ()}
    report = json.loads((out / "track.json").read_text())
    stream = load_stream([drive_40s / "drive.mcap"], load_config(drive_40s / "config.yaml"))
    rel = (stream["gnss"].t_ns - stream.t0_ns) * 1e-9
    assert report["mode"] == "batch"
    assert report["gnss_gaps"][0]["held_out"] == int(np.count_nonzero((rel >= 20) & (rel < 35)))
    res = json.loads((out / "residuals.json").read_text())
    assert {"gnss", "wheels", "mag", "imu"} <= set(res["sensors"])
    [gap] = report["gnss_gaps"]
    assert "fixes' own horizontal noise: sigma 0.42 m" in output
    assert f"vs the batch track with every fix (same calibration): max {gap['full_max_m']:.3f}" \
        in output
    assert gap["full_max_m"] < gap["fix_sigma_m"] / 4


def test_cli_track_writes_a_report_that_roamcal_report_rebuilds(drive_40s: Path, tracked,
                                                                 tmp_path: Path) -> None:
    out = tmp_path / "track"
    shutil.copytree(tracked[0], out)  # the report is removed and rebuilt below
    cal = drive_40s / "truth.yaml"
    geo = json.loads((out / "trajectory.geojson").read_text())
    traj = pd.read_csv(out / "trajectory.csv")
    [line] = [f for f in geo["features"] if f["geometry"]["type"] == "LineString"]
    assert len(line["geometry"]["coordinates"]) == len(traj)
    lon, lat, _ = line["geometry"]["coordinates"][0]
    assert (lat, lon) == pytest.approx((traj.lat[0], traj.lon[0]), abs=1e-7)
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no staging debris
    from mcap.reader import make_reader

    with (out / "estimate.mcap").open("rb") as fh:
        poses = [m.log_time for _, _, m in make_reader(fh).iter_messages(
            topics=["/roamcal/pose"])]
    assert len(poses) == len(traj)  # the track's estimate, one pose per keyframe
    assert poses[0] * 1e-9 == pytest.approx(traj.t[0], abs=1e-6)
    page = (out / "report.html").read_text(encoding="utf-8")
    assert f"calibration held fixed from <code>{cal}</code>" in page
    assert "value ± sigma" not in page and "estimated gains" not in page  # nothing estimated
    gap = json.loads((out / "track.json").read_text())["gnss_gaps"][0]
    for key in ("rms_m", "fix_sigma_m", "full_max_m"):
        assert f"<td>{gap[key]:.3g}</td>" in page, key
    assert page.count("data:image/png;base64,") >= 6
    (out / "report.html").unlink()
    r = _run(["report", str(out)])
    assert r.exit_code == 0, r.output
    rebuilt = (out / "report.html").read_text(encoding="utf-8")
    assert f"calibration held fixed from <code>{cal}</code>" in rebuilt
    assert f"<td>{gap['full_max_m']:.3g}</td>" in rebuilt


@pytest.mark.slow
def test_cli_track_finds_the_config_beside_a_calibrate_run(drive_40s: Path, tmp_path: Path
                                                           ) -> None:
    cal_dir = tmp_path / "cal"
    r = _run(["calibrate", str(drive_40s / "drive.mcap"), "-c", str(drive_40s / "config.yaml"),
              "--out", str(cal_dir)])
    assert r.exit_code == 0, r.output
    out = tmp_path / "track"
    r = _run(["track", str(drive_40s / "drive.mcap"), "--calibration",
              str(cal_dir / "calibration.yaml"), "--out", str(out), "--mode", "fixed-lag",
              "--lag", "3"])
    assert r.exit_code == 0, r.output
    assert "latency p50" in r.output and "departure from the batch track" in r.output
    # the causal track: one pose per keyframe, the TUM file holding trajectory_causal.csv's
    causal = pd.read_csv(out / "trajectory_causal.csv")
    tum = pd.read_csv(out / "trajectory_causal.tum", sep=r"\s+", comment="#", header=None)
    assert len(causal) == len(tum) == len(pd.read_csv(out / "trajectory.csv"))
    assert np.allclose(tum[[1, 2, 3]].to_numpy(), causal[["x", "y", "z"]].to_numpy(), atol=1e-6)
    report = json.loads((out / "track.json").read_text())
    assert report["fixed_lag"]["lag_s"] == 3.0
    page = (out / "report.html").read_text(encoding="utf-8")
    lat = report["fixed_lag"]["latency_ms"]
    assert "Fixed-lag replay" in page and f"p50 {lat['p50_ms']:.3g} ms" in page
    # a calibrate run into a track folder leaves no track files behind (two runs never mix)
    r = _run(["calibrate", str(drive_40s / "drive.mcap"), "-c", str(drive_40s / "config.yaml"),
              "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert not (out / "track.json").exists() and not (out / "trajectory_causal.csv").exists()
    assert "roamcal calibration" in (out / "report.html").read_text(encoding="utf-8")
    # a calibrate folder is not overwritten by accident
    r = _run(["track", str(drive_40s / "drive.mcap"), "--calibration",
              str(cal_dir / "calibration.yaml"), "--out", str(cal_dir)])
    assert r.exit_code != 0 and "holds a calibrate run" in str(r.exception)


def test_cli_mismatch_is_one_line_exit_two(drive_40s: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    cal = yaml.safe_load((drive_40s / "truth.yaml").read_text())
    del cal["sensors"]["mag"]
    bad = tmp_path / "cal.yaml"
    bad.write_text(yaml.safe_dump(cal))
    p = subprocess.run([sys.executable, "-c", "from roamcal.cli import main; main()", "track",
                        str(drive_40s / "drive.mcap"), "--calibration", str(bad), "--config",
                        str(drive_40s / "config.yaml"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, check=False)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    assert "mag" in p.stderr and "not in the calibration" in p.stderr


def test_log_without_a_calibrated_sensor_is_named(tmp_path: Path) -> None:
    """The calibration's config names the magnetometer, but this log never recorded it."""
    from roamcal.io.writer import write_log
    from roamcal.sim import FRAME_IDS
    from roamcal.stream import MeasurementStream
    from roamcal.track import track

    sim = simulate(SimOptions(duration_s=30.0, seed=6))
    stream = MeasurementStream()
    for name, d in sim.stream.items():
        if name != "mag":
            stream.add(d)
    log = write_log(tmp_path / "nomag.mcap", stream, "mcap", frame_ids=FRAME_IDS)
    cal = tmp_path / "calibration.yaml"
    cal.write_text(yaml.safe_dump(sim.calibration))
    (tmp_path / "config.used.yaml").write_text(yaml.safe_dump(sim.config))
    with pytest.raises(TrackError, match=r"no data for configured sensor\(s\) mag .*pass a "
                                         r"--config without those sensors"):
        track([log], cal)


def test_log_starting_without_gnss_is_reckoned_back_from_the_first_fix() -> None:
    sim = simulate(SimOptions(duration_s=60.0, seed=4))
    cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
    res = track_stream(sim.stream, cfg, TrackOptions(drop_gnss=((0.0, 10.0), (50.0, 70.0)),
                                                     sigmas=False))
    traj = res.solution.trajectory
    err = _error(traj, sim.truth)
    t_rel = traj.t.to_numpy() - sim.stream.t0_ns * 1e-9
    assert float(err[t_rel <= 10.0].max()) < 0.5
    assert float(err[t_rel >= 50.0].max()) < 0.5  # and the end, with no fix after 50 s
    assert [g.cut for g in res.gaps] == [True, True]


def test_a_track_write_that_fails_leaves_the_earlier_track_folder_as_it_was(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from roamcal.report import html
    from roamcal.track import write_outputs

    sim = simulate(SimOptions(duration_s=30.0, seed=8))
    cfg, _ = tracking_config(parse_config(sim.config), sim.calibration)
    out = tmp_path / "track"
    first = track_stream(sim.stream, cfg, TrackOptions(sigmas=False))
    written = write_outputs(out, first)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {p.name for p in written} == set(before) >= {"report.html", "trajectory.geojson",
                                                        "estimate.mcap", "track.json"}
    second = track_stream(sim.stream, cfg, TrackOptions(drop_gnss=((10.0, 20.0),),
                                                        sigmas=False))

    def broken(run_dir: Path, out: Path | None = None) -> Path:
        raise OSError("disk full")

    monkeypatch.setattr(html, "write_report", broken)
    with pytest.raises(OSError, match="disk full"):
        write_outputs(out, second)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
