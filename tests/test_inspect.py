"""`roamcal inspect`: topic table, JSON, gaps, starter config accepted by the validator."""

from __future__ import annotations

import json
from pathlib import Path

import logfactory as lf
import numpy as np
import pytest
import tflog
import yaml
from cliutil import run_cli
from rich.console import Console

from roamcal.config import load_config, parse_config
from roamcal.inspect import (
    TopicReport,
    inspect_logs,
    print_drop_summary,
    tf_candidate,
)
from roamcal.io import load_stream
from roamcal.io.tf import LogFrames, Transform
from roamcal.models.pose import planar_reason

REAL = Path(__file__).resolve().parents[2] / "shared/data/real"

REAL_LOGS = {
    "husky_gps_imu_odom.bag": {"/imu/data": ("imu", 30.0), "/fix": ("gnss", 2.5),
                               "/husky_velocity_controller/odom": ("odometry", 10.0)},
    "turtlebot_odom_ros2.mcap": {"/odom": ("odometry", 27.0), "/amcl_pose": ("pose", None),
                                 "/tf": (None, None)},
    "phidgets_imu_mag_nan.bag": {"/imu/data_raw": ("imu", 248.0),
                                 "/imu/mag": ("magnetometer", 248.0)},
}


@pytest.mark.parametrize("name", sorted(REAL_LOGS))
def test_inspect_real_logs(name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                           capsys: pytest.CaptureFixture[str]) -> None:
    path = REAL / name
    if not path.exists():
        pytest.skip(f"{path} not present")
    code, out, _ = run_cli(monkeypatch, capsys, "inspect", path)
    assert code == 0
    for topic in REAL_LOGS[name]:
        assert topic in out

    code, out, _ = run_cli(monkeypatch, capsys, "inspect", "--json", path,
                           "--write-config", tmp_path / "starter.yaml")
    assert code == 0
    rows = {r["topic"]: r for r in json.loads(out)}
    for topic, (kind, rate) in REAL_LOGS[name].items():
        assert rows[topic]["kind"] == kind
        if rate:
            assert rows[topic]["rate_hz"] == pytest.approx(rate, rel=0.05)

    cfg = load_config(tmp_path / "starter.yaml")  # the validator accepts it
    wanted = {t: k for t, (k, _) in REAL_LOGS[name].items() if k}
    assert {s.topic: s.kind.value for s in cfg.sensors.values()} == wanted
    stream = load_stream([path], cfg)  # and it reads the log
    assert {d.source.topic for d in stream.values()} == set(wanted)


def test_counts_rates_and_gaps(tmp_path: Path) -> None:
    def gappy(ts: object, i: int, ros1: bool) -> tuple[int, object]:
        log, msg = lf.SPECS[0].build(ts, i, ros1)
        return log + (1_000_000_000 if i >= 60 else 0), msg  # one 1 s gap at 100 Hz

    path = lf.write(tmp_path / "gap.bag", "ros1",
                    (lf.Spec("/imu", "sensor_msgs/msg/Imu", 100, gappy), lf.SPECS[1]))
    reports = {r.topic: r for r in inspect_logs([path])}
    imu = reports["/imu"]
    assert imu.count == 100 and imu.gaps == 1
    assert imu.largest_gap_s == pytest.approx(1.01)
    assert imu.span_s == pytest.approx(1.99)
    assert reports["/gnss/fix"].rate_hz == pytest.approx(5.0)
    assert (imu.kind, imu.sensor) == ("imu", "imu")


def test_custom_types_get_no_role_but_are_listed(tmp_path: Path) -> None:
    path = lf.write(tmp_path / "drive.mcap", "mcap")
    reports = {r.topic: r for r in inspect_logs([path])}
    assert reports["/wheels"].msgtype == lf.QUAD and reports["/wheels"].kind is None
    assert reports["/wheels"].count == 20


def test_write_config_with_nothing_readable(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    path = lf.write(tmp_path / "wheels.mcap", "mcap", (lf.SPECS[3],))
    code, _, err = run_cli(monkeypatch, capsys, "inspect", path, "--write-config",
                           tmp_path / "c.yaml")
    assert code == 2 and "fields:" in err and not (tmp_path / "c.yaml").exists()


def test_inspect_with_config_prints_drop_summary(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = lf.write(tmp_path / "drive.mcap", "mcap")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("sensors:\n  imu: {kind: imu, topic: /imu/data}\n"
                   "  gps: {kind: gnss, topic: /gnss/fix}\n")
    code, out, err = run_cli(monkeypatch, capsys, "inspect", path, "-c", cfg)
    assert "import summary" in out and "NO_FIX" in out and "NaN/inf" in out
    # the 2 s log is too short: inspect says what calibrate would refuse, and exits 2 as it does
    assert code == 2 and "calibrate would refuse" in err and "covers only" in err


def test_drop_summary_table(tmp_path: Path) -> None:
    stream = load_stream([lf.write(tmp_path / "d.bag", "ros1-lz4")])
    console = Console(record=True, width=200)
    print_drop_summary(stream, console)
    text = console.export_text()
    rows = [line.split() for line in text.splitlines()]
    imu = next(r for r in rows if r and r[0] == "imu_data")
    assert imu == ["imu_data", "imu", "/imu/data", "50", "49", "1", "0", "1/0", "0", "1"]
    assert "NO_FIX" in text  # and the warnings follow the table


@pytest.mark.parametrize("fmt", lf.FORMATS)
def test_inspect_every_format(tmp_path: Path, fmt: str) -> None:
    path = lf.write(tmp_path / f"drive{lf.suffix(fmt)}", fmt)
    reports = {r.topic: r for r in inspect_logs([path])}
    assert {t: r.count for t, r in reports.items()} == {s.topic: s.count for s in lf.SPECS}
    assert reports["/imu/data"].rate_hz == pytest.approx(100.0)
    assert reports["/imu/mag"].kind == "magnetometer"


# ----------------------------------------------------------------------------- tf pose sources


def _uncommented(text: str, name: str) -> dict[str, object]:
    """The commented-out sensor ``name`` of a starter config, uncommented and parsed."""
    lines = text.splitlines()
    start = lines.index(f"  # {name}:")
    block = ["sensors:", f"  {name}:"]
    for line in lines[start + 1:]:
        if not line.startswith("  #   "):
            break
        block.append("    " + line[len("  #   "):])
    return yaml.safe_load("\n".join(block))["sensors"][name]


@pytest.mark.skipif(not (REAL / "turtlebot_odom_ros2.mcap").exists(),
                    reason="turtlebot MCAP not present")
def test_turtlebot_tf_candidate_and_planar_amcl(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    path = REAL / "turtlebot_odom_ros2.mcap"
    code, out, _ = run_cli(monkeypatch, capsys, "inspect", path)
    assert code == 0 and "pose candidate: map -> odom -> base_link" in out
    starter = tmp_path / "starter.yaml"
    code, out, _ = run_cli(monkeypatch, capsys, "inspect", "--json", path,
                           "--write-config", starter)
    assert code == 0
    rows = {r["topic"]: r for r in json.loads(out)}
    assert rows["/tf"]["tf_pose"] == "map -> odom -> base_link"
    assert rows["/tf"]["kind"] is None and rows["/amcl_pose"]["tf_pose"] is None
    # amcl is 2-D (measured: z spans 0 cm, roll and pitch 0 deg): planar, with the reason
    cfg = load_config(starter)
    assert cfg.sensors["amcl_pose"].planar and not cfg.sensors["odom"].planar
    text = starter.read_text()
    assert "# planar: over the log z spans 0 cm" in text
    # beside amcl_pose the tf chain is commented out: the same estimate counted once
    assert "tf_pose" not in cfg.sensors
    assert "/amcl_pose gives the same estimate (frame map): use one, not both" in text
    entry = _uncommented(text, "tf_pose")
    assert entry["parent_frame"] == "map" and entry["child_frame"] == "base_link"
    assert entry["topic"] == "/tf" and entry["planar"] is True
    doc = yaml.safe_load(text)
    doc["sensors"] = {"tf_pose": entry, "odom": doc["sensors"]["odom"]}
    stream = load_stream([path], parse_config(doc, "<uncommented>"))
    assert len(stream["tf_pose"]) > 100


def test_tf_chain_is_the_position_source_of_a_log_without_one(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    log = tflog.write_tf_log(tmp_path / "imu_tf.mcap", "mcap", monkeypatch, extra=(lf.SPECS[0],))
    starter = tmp_path / "starter.yaml"
    code, _, err = run_cli(monkeypatch, capsys, "inspect", log, "--write-config", starter)
    assert code == 0, err
    cfg = load_config(starter)
    tf = cfg.sensors["tf_pose"]
    assert (tf.topic, tf.parent_frame, tf.child_frame) == ("/tf", "map", "base_link")
    assert not tf.planar  # the synthetic chain rolls and pitches
    assert "no other position source" in starter.read_text()
    assert "no position source" not in err
    assert len(load_stream([log], cfg)["tf_pose"]) == len(tflog.truth(False)[0])


def _frames(*links: tuple[str, str, str], ids: dict[str, str] | None = None) -> LogFrames:
    """LogFrames of (topic, parent, child) links and topic frame ids."""
    return LogFrames([Transform(p, c, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), t)
                      for t, p, c in links], dict(ids or {}))


def _topic(topic: str, kind: str | None) -> TopicReport:
    return TopicReport("log.mcap", topic, "x/msg/Y", 10, 1.0, 0.0, 1.0, 1.0, 0.0, 0, kind,
                       topic.strip("/"))


def test_tf_candidate_prefers_a_world_frame_and_skips_the_odometry_itself() -> None:
    wheel = ("/tf", "odom", "base_link")
    amcl = ("/tf", "map", "odom")
    static = ("/tf_static", "base_link", "laser")
    odom = [_topic("/odom", "odometry")]
    got = tf_candidate(_frames(wheel, amcl, static), [])
    assert got is not None and (got.parent_frame, got.child_frame) == ("map", "base_link")
    assert got.chain == "map -> odom -> base_link" and got.covered_by is None
    # odom -> base_link alone: a pose source only when no odometry topic is that same chain
    alone = tf_candidate(_frames(wheel, static), [])
    assert alone is not None and alone.parent_frame == "odom"
    assert tf_candidate(_frames(wheel, static, ids={"/odom": "odom"}), odom) is None
    # a pose topic in the same world frame covers it; a static-only chain is no candidate
    pose = [_topic("/amcl_pose", "pose")]
    covered = tf_candidate(_frames(wheel, amcl, ids={"/amcl_pose": "map"}), pose)
    assert covered is not None and covered.covered_by == "/amcl_pose"
    assert tf_candidate(_frames(("/tf", "base_link", "wheel"), ("/tf_static", "map",
                                                                  "base_link")), []) is None


def test_planar_reason_thresholds() -> None:
    n = 50
    level = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    assert planar_reason(np.zeros(n), level) is not None
    assert planar_reason(np.linspace(0.0, 0.03, n), level) is None  # z spans 3 cm
    tilt = np.tile([np.cos(0.5 * np.radians(1.0)), np.sin(0.5 * np.radians(1.0)), 0.0, 0.0],
                   (n, 1))
    assert planar_reason(np.zeros(n), tilt) is None  # rolled 1 deg
