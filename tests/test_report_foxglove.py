"""estimate.mcap: what Foxglove (and ROS tools) read from a run, checked against the run's files.

Read back with mcap's own reader and the protobuf and ROS 2 decoders, as Foxglove would.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders
from scipy.spatial.transform import Rotation
from simrun import SimRun

from roamcal import pipeline
from roamcal.geometry import rpy_to_matrix
from roamcal.report import ESTIMATE_MCAP_FILE
from roamcal.report.foxglove import DOWNWEIGHTED_RGBA
from roamcal.report.plotdata import forward_speed
from roamcal.report.residuals_csv import read_residuals_csv
from roamcal.report.trajectory import read_trajectory


@dataclass
class Channel:
    """One topic of estimate.mcap, decoded."""

    schema: str
    schema_encoding: str
    encoding: str
    log_times: list[int]
    messages: list[Any]


def read_estimate(path: Path) -> dict[str, Channel]:
    """Decode every message of an estimate.mcap (JSON channels with json.loads), by topic."""
    out: dict[str, Channel] = {}
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[ProtobufDecoders(), Ros2Decoders()])
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            out[ch.topic] = Channel(schema.name, schema.encoding, ch.message_encoding, [], [])
        for _, channel, message in reader.iter_messages(log_time_order=False):
            out[channel.topic].log_times.append(message.log_time)
        fh.seek(0)
        reader = make_reader(fh, decoder_factories=[ProtobufDecoders(), Ros2Decoders()])
        binary = [t for t, c in out.items() if c.encoding != "json"]
        for _, channel, _msg, decoded in reader.iter_decoded_messages(topics=binary):
            out[channel.topic].messages.append(decoded)
        fh.seek(0)
        reader = make_reader(fh)
        json_topics = [t for t, c in out.items() if c.encoding == "json"]
        for _, channel, message in reader.iter_messages(topics=json_topics):
            out[channel.topic].messages.append(json.loads(message.data))
    return out


@dataclass
class Run:
    """A calibrated simulated drive and its estimate.mcap, decoded."""

    log: Path
    out: Path
    result: pipeline.RunResult
    channels: dict[str, Channel]
    csv: pd.DataFrame


def _decoded(log: Path, out: Path, result: pipeline.RunResult) -> Run:
    """Return a calibrate run with its estimate.mcap and trajectory.csv read back."""
    return Run(log, out, result, read_estimate(out / ESTIMATE_MCAP_FILE),
               read_trajectory(out / "trajectory.csv"))


@pytest.fixture(scope="module")
def run(sim_run: SimRun) -> Run:
    return _decoded(sim_run.log, sim_run.out, sim_run.result)


@pytest.fixture(scope="module")
def attitude_run(sim_run: SimRun, tmp_path_factory: pytest.TempPathFactory) -> Run:
    """Calibrate the same log with only the IMU and the magnetometer (attitude-only graph)."""
    config = replace(sim_run.config, sensors={n: sim_run.config.sensors[n]
                                              for n in ("imu", "mag")})
    out = tmp_path_factory.mktemp("attitude") / "out"
    return _decoded(sim_run.log, out, pipeline.calibrate([sim_run.log], config, out))


def _stamp_ns(ts: Any) -> int:
    """Return a protobuf Timestamp or ROS 2 Time (decoded) as ns."""
    if hasattr(ts, "nanosec"):
        return ts.sec * 1_000_000_000 + ts.nanosec
    return ts.seconds * 1_000_000_000 + ts.nanos


def _csv_close(a: Any, b: Any) -> bool:
    """Return whether values agree to trajectory.csv's 10 significant digits."""
    return bool(np.allclose(np.asarray(a, dtype=float), b, rtol=1e-9, atol=1e-9))


def _xyz(v: Any) -> list[float]:
    return [v.x, v.y, v.z]


def _quat_wxyz(q: Any) -> list[float]:
    return [q.w, q.x, q.y, q.z]


def test_every_channel_has_its_schema_and_encoding(run: Run) -> None:
    found = {t: (c.schema, c.schema_encoding, c.encoding) for t, c in run.channels.items()}
    pb = ("protobuf", "protobuf")
    assert found == {
        "/roamcal/pose": ("foxglove.PoseInFrame", *pb),
        "/roamcal/fix": ("foxglove.LocationFix", *pb),
        "/roamcal/tf": ("foxglove.FrameTransform", *pb),
        "/roamcal/tf_static": ("foxglove.FrameTransforms", *pb),
        "/roamcal/odom": ("nav_msgs/msg/Odometry", "ros2msg", "cdr"),
        "/roamcal/gnss/gnss/fix": ("foxglove.LocationFix", *pb),
        "/roamcal/residuals/gnss": ("roamcal.residual.gnss", "jsonschema", "json"),
        "/roamcal/residuals/imu": ("roamcal.residual.imu", "jsonschema", "json"),
        "/roamcal/residuals/mag": ("roamcal.residual.magnetometer", "jsonschema", "json"),
        "/roamcal/residuals/wheels": ("roamcal.residual.ackermann", "jsonschema", "json"),
    }


def test_message_counts_match_the_trajectory_fixes_and_residuals(run: Run) -> None:
    n = len(run.csv)
    for topic in ("/roamcal/pose", "/roamcal/fix", "/roamcal/tf", "/roamcal/odom"):
        assert len(run.channels[topic].messages) == n, topic
    assert len(run.channels["/roamcal/tf_static"].messages) == 1
    assert (len(run.channels["/roamcal/gnss/gnss/fix"].messages)
            == len(run.result.stream["gnss"].table))
    residuals = read_residuals_csv(run.out / "residuals.csv")
    for sensor, rows in residuals.groupby("sensor"):
        per_reading = len(rows) // rows["component"].nunique()
        assert len(run.channels[f"/roamcal/residuals/{sensor}"].messages) == per_reading


def test_file_lines_up_with_the_log_in_time_order(run: Run) -> None:
    with run.log.open("rb") as fh:
        stats = make_reader(fh).get_summary().statistics
    times = [t for c in run.channels.values() for t in c.log_times]
    assert stats.message_start_time <= min(times) and max(times) <= stats.message_end_time
    with (run.out / ESTIMATE_MCAP_FILE).open("rb") as fh:
        in_file = [m.log_time for _, _, m in make_reader(fh).iter_messages(log_time_order=False)]
    assert in_file == sorted(in_file)  # written in time order: plays without seeking back


def test_poses_equal_trajectory_csv(run: Run) -> None:
    poses = run.channels["/roamcal/pose"].messages
    assert {p.frame_id for p in poses} == {"enu"}
    stamps = np.array([_stamp_ns(p.timestamp) for p in poses])
    assert np.array_equal(stamps, run.csv["t_ns"].to_numpy())
    assert np.array_equal(stamps, run.channels["/roamcal/pose"].log_times)
    assert _csv_close([_xyz(p.pose.position) for p in poses], run.csv[["x", "y", "z"]])
    assert _csv_close([_quat_wxyz(p.pose.orientation) for p in poses],
                      run.csv[["qw", "qx", "qy", "qz"]])
    tfs = run.channels["/roamcal/tf"].messages
    assert {(t.parent_frame_id, t.child_frame_id) for t in tfs} == {("enu", "base_link")}
    assert _csv_close([_xyz(t.translation) for t in tfs], run.csv[["x", "y", "z"]])


def test_fix_track_has_lat_lon_alt_and_the_position_sigmas(run: Run) -> None:
    fixes = run.channels["/roamcal/fix"].messages
    assert _csv_close([[f.latitude, f.longitude, f.altitude] for f in fixes],
                      run.csv[["lat", "lon", "alt"]].to_numpy())
    cov = np.array([list(f.position_covariance) for f in fixes]).reshape(-1, 3, 3)
    sigma = run.csv[["sigma_x", "sigma_y", "sigma_z"]].to_numpy()
    assert _csv_close(np.sqrt(np.diagonal(cov, axis1=1, axis2=2)), sigma)
    assert {f.position_covariance_type for f in fixes} == {2}  # DIAGONAL_KNOWN


def test_odometry_decodes_with_the_pose_and_the_body_frame_velocity(run: Run) -> None:
    odom = run.channels["/roamcal/odom"].messages
    assert {(o.header.frame_id, o.child_frame_id) for o in odom} == {("enu", "base_link")}
    assert np.array_equal([_stamp_ns(o.header.stamp) for o in odom], run.csv["t_ns"])
    assert _csv_close([_xyz(o.pose.pose.position) for o in odom], run.csv[["x", "y", "z"]])
    assert _csv_close([_quat_wxyz(o.pose.pose.orientation) for o in odom],
                      run.csv[["qw", "qx", "qy", "qz"]])
    cov = np.array([o.pose.covariance for o in odom]).reshape(-1, 6, 6)
    assert np.allclose(np.sqrt(np.diagonal(cov[:, :3, :3], axis1=1, axis2=2)),
                       run.csv[["sigma_x", "sigma_y", "sigma_z"]].to_numpy())
    assert np.all(np.diagonal(cov[:, 3:, 3:], axis1=1, axis2=2) == -1.0)  # not estimated
    linear = np.array([_xyz(o.twist.twist.linear) for o in odom])
    assert np.allclose(linear[:, 0], forward_speed(run.csv), rtol=1e-8, atol=1e-8)
    speed = np.linalg.norm(run.csv[["vx", "vy", "vz"]].to_numpy(), axis=1)
    assert np.allclose(np.linalg.norm(linear, axis=1), speed)
    assert speed.max() > 2.0 and np.abs(linear[:, 1]).max() < 0.2 * speed.max()  # a car


def test_gnss_antenna_frame_equals_the_calibrated_lever_arm(run: Run) -> None:
    (static,) = run.channels["/roamcal/tf_static"].messages
    frames = {t.child_frame_id: t for t in static.transforms}
    assert set(frames) == set(run.result.config.sensors)
    assert {t.parent_frame_id for t in static.transforms} == {"base_link"}
    doc = yaml.safe_load((run.out / "calibration.yaml").read_text())
    lever = doc["sensors"]["gnss"]["lever_arm"]["value"]
    assert np.allclose(_xyz(frames["gnss"].translation), lever, rtol=0, atol=1e-12)
    for name, sc in run.result.config.sensors.items():
        rot = Rotation.from_quat([frames[name].rotation.x, frames[name].rotation.y,
                                  frames[name].rotation.z, frames[name].rotation.w])
        assert np.allclose(rot.as_matrix(), rpy_to_matrix(np.array(sc.rotation_rpy)))


def test_measured_fixes_carry_the_log_positions_and_flag_downweighted(run: Run) -> None:
    fixes = run.channels["/roamcal/gnss/gnss/fix"].messages
    table = run.result.stream["gnss"].table
    assert np.array_equal([_stamp_ns(f.timestamp) for f in fixes], table["t_ns"].to_numpy())
    assert np.allclose([[f.latitude, f.longitude, f.altitude] for f in fixes],
                       table[["lat", "lon", "alt"]].to_numpy(), rtol=0, atol=1e-12)
    assert {f.frame_id for f in fixes} == {"gnss"}
    res = run.result.solution.residuals["gnss"].table
    down = set(res.loc[res["downweighted"].to_numpy(dtype=bool), "t_ns"])
    coloured = {_stamp_ns(f.timestamp) for f in fixes if f.HasField("color")}
    assert coloured == down
    assert all((f.color.r, f.color.g, f.color.b, f.color.a) == DOWNWEIGHTED_RGBA
               for f in fixes if f.HasField("color"))


def test_residual_messages_equal_residuals_csv(run: Run) -> None:
    residuals = read_residuals_csv(run.out / "residuals.csv")
    for sensor, rows in residuals.groupby("sensor", sort=False):
        msgs = run.channels[f"/roamcal/residuals/{sensor}"].messages
        got: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
        for m in msgs:
            t = m["timestamp"]["sec"] + m["timestamp"]["nsec"] * 1e-9
            for comp, value in m["residual"].items():
                got[comp].append((t, value, m["whitened"][comp]))
        for comp, part in rows.groupby("component", sort=False):
            t, value, white = np.array(got[comp], dtype=float).T
            assert np.allclose(t, part["t"].to_numpy(), rtol=0, atol=1e-6)
            # residuals.csv keeps float32 digits
            assert np.allclose(value, part["residual"].to_numpy(), rtol=1e-6, atol=1e-30)
            assert np.allclose(white, part["whitened"].to_numpy(), rtol=1e-6, atol=1e-6)
    gnss = run.channels["/roamcal/residuals/gnss"].messages
    norms = np.array([m["whitened_norm"] for m in gnss])
    white = np.array([[m["whitened"][c] for c in "enu"] for m in gnss])
    assert np.allclose(norms, np.linalg.norm(white, axis=1))


def test_residual_schema_names_the_components_and_units(run: Run) -> None:
    with (run.out / ESTIMATE_MCAP_FILE).open("rb") as fh:
        summary = make_reader(fh).get_summary()
    schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()
               if s.encoding == "jsonschema"}
    gnss = schemas["roamcal.residual.gnss"]["properties"]
    assert set(gnss["residual"]["properties"]) == {"e", "n", "u"}
    assert gnss["residual"]["properties"]["e"]["description"] == "m"
    msg = run.channels["/roamcal/residuals/gnss"].messages[0]
    assert set(msg) <= set(gnss) and set(msg["residual"]) == {"e", "n", "u"}


def test_attitude_only_run_writes_orientations_without_positions(attitude_run: Run) -> None:
    run = attitude_run
    assert run.result.pipeline == "attitude-only"
    ch = run.channels
    assert "/roamcal/fix" not in ch and not any(t.startswith("/roamcal/gnss/") for t in ch)
    assert {"/roamcal/residuals/mag", "/roamcal/tf_static"} <= set(ch)
    poses = ch["/roamcal/pose"].messages
    assert len(poses) == len(run.csv) and run.csv["x"].isna().all()
    assert _csv_close([_quat_wxyz(p.pose.orientation) for p in poses],
                      run.csv[["qw", "qx", "qy", "qz"]])
    assert np.all(np.array([_xyz(p.pose.position) for p in poses]) == 0.0)
    cov = np.array([o.pose.covariance for o in ch["/roamcal/odom"].messages]).reshape(-1, 6, 6)
    assert np.all(np.diagonal(cov, axis1=1, axis2=2) == -1.0)  # position not estimated either
