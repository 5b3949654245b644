"""Poses from tf: a kind: pose sensor on /tf composes parent_frame -> child_frame from the tree.

Synthetic logs (:mod:`tflog`) carry map -> odom at 4 Hz and odom -> base_link at 50 Hz on /tf,
with base_link -> base_footprint on /tf_static, published from a truth built first. The real
turtlebot MCAP checks the chain against amcl's own /amcl_pose.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import logfactory as lf
import numpy as np
import pytest
import tflog
import yaml
from cliutil import refused, run_cli
from tflog import SEC, TURTLEBOT, tf_config, truth, write_tf_log

from roamcal import geometry as geo
from roamcal.config import parse_config
from roamcal.io import load_stream
from roamcal.io.tf_poses import Link, interpolate


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2-sqlite3"])
@pytest.mark.parametrize("invert", [False, True], ids=["odom->base_link", "base_link->odom"])
def test_composed_poses_equal_thetruth(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                        fmt: str, invert: bool) -> None:
    log = write_tf_log(tmp_path / f"tf{lf.suffix(fmt)}", fmt, monkeypatch, invert)
    data = load_stream([log], parse_config(tf_config(child_frame="/base_footprint")))["tf_pose"]
    t, pos, rot = truth(invert)
    assert np.array_equal(data.t_ns, t)
    assert np.abs(data.values("x", "y", "z") - pos).max() < 1e-9
    got = geo.quat_to_matrix(data.values("qw", "qx", "qy", "qz"))
    assert np.abs(geo.so3_log(np.swapaxes(got, 1, 2) @ rot)).max() < 1e-9
    assert data.kind.value == "pose" and not any(c.startswith("var_") for c in data.table)
    assert data.drops.read == 29 and data.drops.default_covariance == len(t)
    assert (data.drops.tf_repeated, data.drops.tf_outside_span) == (1, 5)  # as the notes say
    assert data.drops.read - data.drops.tf_repeated - data.drops.tf_outside_span == len(t)
    notes = " | ".join(data.warnings)
    assert "dropped 5 of 29 poses" in notes  # 3 before the odometry starts, 2 after it ends
    assert "outside the time span of odom -> base_link" in notes or "base_link -> odom" in notes
    assert "kept the 28 of 29 map -> odom stamps where it changes" in notes
    assert "carries no covariance" in notes and "noise.position" in notes


def test_stamp_log_uses_log_times(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    log = write_tf_log(tmp_path / "tf.mcap", "mcap", monkeypatch)
    data = load_stream([log], parse_config(tf_config(stamp="log")))["tf_pose"]
    assert np.array_equal(data.t_ns, truth(False)[0] + lf.LOG_DELAY_NS)


@pytest.mark.parametrize(("frames", "names"), [
    ({"parent_frame": "mapp"}, ("sensors.tf_pose.parent_frame", "no frame 'mapp'",
                                "did you mean 'map'", "base_footprint, base_link")),
    ({"child_frame": "landmark"}, ("sensors.tf_pose", "'map' and 'landmark' are not connected",
                                   "landmark's: landmark, world")),
    ({"parent_frame": "base_link"}, ("sensors.tf_pose", "base_link -> base_footprint",
                                     "only tf_static links", "not a pose source")),
    ({"parent_frame": "imu_link", "child_frame": "base_footprint"},
     ("imu_link -> base_link -> base_footprint", "not a pose source")),
], ids=["missing-frame", "disconnected", "static-only", "static-inverted"])
def test_bad_chain_is_one_line_before_the_solve(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str],
                                                frames: dict[str, str],
                                                names: tuple[str, ...]) -> None:
    log = write_tf_log(tmp_path / "tf.mcap", "mcap", monkeypatch)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(tf_config(**frames)))
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", log, "--config", cfg,
                           "--out", tmp_path / "out")
    refused(code, err, str(log), "[/tf]", *names)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("sensor", "names"), [
    ({"kind": "pose", "topic": "/tf"}, ("sensors.tf_pose.parent_frame", "missing",
                                        "child_frame")),
    ({"kind": "pose", "topic": "/tf", "parent_frame": "map"},
     ("sensors.tf_pose.child_frame", "missing")),
    ({"kind": "pose", "topic": "/amcl_pose", "parent_frame": "map", "child_frame": "base_link"},
     ("sensors.tf_pose.parent_frame", "not a tf topic")),
    ({"kind": "odometry", "topic": "/tf", "parent_frame": "map", "child_frame": "base_link"},
     ("sensors.tf_pose.parent_frame", "only a sensor of kind: pose")),
    ({"kind": "pose", "topic": "/tf", "parent_frame": "map", "child_frame": "/map"},
     ("sensors.tf_pose.child_frame", "is parent_frame (map) itself")),
], ids=["no-keys", "one-key", "not-tf", "not-pose", "same-frame"])
def test_bad_keys_are_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                               capsys: pytest.CaptureFixture[str], sensor: dict[str, str],
                               names: tuple[str, ...]) -> None:
    log = write_tf_log(tmp_path / "tf.mcap", "mcap", monkeypatch)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"sensors": {"tf_pose": sensor}}))
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", log, "--config", cfg,
                           "--out", tmp_path / "out")
    refused(code, err, str(cfg), *names)


def test_tf_keys_on_a_topic_of_another_type_are_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    imu = lf.SPECS[0]  # a log whose /tf carries sensor_msgs/Imu: the name says tf, the type not
    log = lf.write(tmp_path / "odd.mcap", "mcap", (lf.Spec("/tf", imu.msgtype, 20, imu.build),))
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(tf_config()))
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", log, "--config", cfg,
                           "--out", tmp_path / "out")
    refused(code, err, "sensors.tf_pose.parent_frame", "carries sensor_msgs/msg/Imu")


def test_existing_configs_keep_their_shape() -> None:
    plain = parse_config({"sensors": {"p": {"kind": "pose", "topic": "/amcl_pose"}}})
    assert plain.sensors["p"].parent_frame is None
    assert "parent_frame" not in plain.to_dict()["sensors"]["p"]
    tf = parse_config(tf_config(parent_frame="/map"))
    entry = tf.to_dict()["sensors"]["tf_pose"]
    assert (entry["parent_frame"], entry["child_frame"]) == ("map", "base_footprint")
    again = parse_config(tf.to_dict()).sensors["tf_pose"]  # config.used.yaml reads back
    assert (again.parent_frame, again.child_frame) == ("map", "base_footprint")


# ----------------------------------------------------------------------------- the turtlebot


def _turtlebot_streams() -> Any:
    cfg = parse_config({"sensors": {
        "tf_pose": {"kind": "pose", "topic": "/tf", "parent_frame": "map",
                    "child_frame": "base_link"},
        "amcl": {"kind": "pose", "topic": "/amcl_pose"},
        "odo": {"kind": "pose", "topic": "/odom"}}})  # odom -> base_link, as a pose
    return load_stream([TURTLEBOT], cfg)


def _poses(data: Any) -> tuple[np.ndarray, np.ndarray]:
    v = data.values("x", "y", "z", "qw", "qx", "qy", "qz")
    return v[:, :3], geo.quat_to_matrix(v[:, 3:])


@pytest.mark.skipif(not TURTLEBOT.exists(), reason="turtlebot MCAP not present")
def test_turtlebot_tf_chain_agrees_with_amcl_pose() -> None:
    """amcl publishes map -> odom from the estimate of /amcl_pose, dated 1 s later (nav2's
    transform_tolerance) and republished unchanged at 10 Hz in between."""
    s = _turtlebot_streams()
    tf, amcl, odo = s["tf_pose"], s["amcl"], s["odo"]
    assert 125 <= len(tf) <= len(amcl)  # one pose per amcl update, not 921 repeats
    p_tf, r_tf = _poses(tf)
    p_a, r_a = _poses(amcl)
    p_o, r_o = _poses(odo)
    wheel = Link("odom", "base_link", False, odo.t_ns, p_o, r_o)

    # each tf pose is amcl's estimate 1 s before, carried forward by the odometry: exactly
    j = np.clip(np.searchsorted(amcl.t_ns, tf.t_ns - SEC), 0, len(amcl) - 1)
    paired = np.flatnonzero(np.abs(amcl.t_ns[j] - (tf.t_ns - SEC)) < 5_000_000)
    assert len(paired) >= len(tf) - 5
    j = j[paired]
    pa, ra, _ = interpolate(wheel, amcl.t_ns[j])
    pb, rb, _ = interpolate(wheel, tf.t_ns[paired])
    r_c = r_a[j] @ np.swapaxes(ra, 1, 2)  # map -> odom of that estimate
    pred_p = p_a[j] + np.einsum("nij,nj->ni", r_c, pb - pa)
    assert np.abs(pred_p - p_tf[paired]).max() < 1e-9
    pred_r = r_c @ rb
    assert np.abs(geo.so3_log(np.swapaxes(pred_r, 1, 2) @ r_tf[paired])).max() < 1e-9

    # at amcl's stamps, tf's map -> base_link (the latest tf pose carried forward by the
    # odometry) still holds the previous estimate: measured 3.9 / 3.0 cm RMS in x / y
    k = np.searchsorted(tf.t_ns, amcl.t_ns, side="right") - 1
    ok = (k >= 0) & (amcl.t_ns <= tf.t_ns[-1])
    k, at = k[ok], amcl.t_ns[ok]
    p0, r0, _ = interpolate(wheel, tf.t_ns[k])
    p1, _, _ = interpolate(wheel, at)
    r_c = r_tf[k] @ np.swapaxes(r0, 1, 2)
    p_at = p_tf[k] + np.einsum("nij,nj->ni", r_c, p1 - p0)
    err = p_at - p_a[ok]
    rms = np.sqrt(np.mean(err[:, :2] ** 2, axis=0))
    assert np.all(rms < 0.05), rms
    assert np.median(np.linalg.norm(err, axis=1)) < 0.04


@pytest.mark.skipif(not TURTLEBOT.exists(), reason="turtlebot MCAP not present")
def test_turtlebot_calibrates_from_the_tf_chain(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "tf.yaml"
    cfg.write_text(yaml.safe_dump({"sensors": {
        "tf_pose": {"kind": "pose", "topic": "/tf", "parent_frame": "map",
                    "child_frame": "base_link"},
        "odom": {"kind": "odometry", "topic": "/odom",
                 "estimate": ["speed_scale", "yaw_rate_scale", "time_offset"]}}}))
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", TURTLEBOT, "--config", cfg,
                           "--out", out)
    assert code in (0, 1), err
    got = yaml.safe_load((out / "calibration.yaml").read_text())["sensors"]["odom"]
    for name in ("speed_scale", "yaw_rate_scale"):
        value, sigma = float(got[name]["value"]), float(got[name]["sigma"])
        assert 0 < sigma < 0.02 and abs(value - 1.0) < 0.05, (name, value, sigma)


def test_split_ros2_bag_reads_the_chain_across_its_files(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bag = tflog.write_split_bag(tmp_path / "bag", monkeypatch)
    data = load_stream([bag], parse_config(tf_config()))["tf_pose"]
    t, pos, _ = truth(False)
    assert np.array_equal(data.t_ns, t)
    assert np.abs(data.values("x", "y", "z") - pos).max() < 1e-9
