"""`roamcal inspect`: topic table, JSON, gaps, starter config accepted by the validator."""

from __future__ import annotations

import json
from pathlib import Path

import logfactory as lf
import pytest
from cliutil import run_cli
from rich.console import Console

from roamcal.config import load_config
from roamcal.inspect import inspect_logs, print_drop_summary
from roamcal.io import load_stream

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
