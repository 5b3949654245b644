"""Bad values are refused in one line naming file, topic or key, or dropped and counted (issue 15).

Each test reproduces a case of the issue that was accepted silently (exit 0 with a wrong
result) or ended in a traceback before the fix.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml
from cliutil import run_cli
from logfactory import T0, Spec, header, write

from roamcal.batch.gates import GateError, parse_gates, parse_rule
from roamcal.config import load_config, merge_calibration, parse_config
from roamcal.errors import ConfigError, GateFailed, LogReadError
from roamcal.io import load_stream
from roamcal.report import diff

SAMPLE = Path(__file__).resolve().parents[1] / "sample_logs" / "drive_60s"


def one_line(err: pytest.ExceptionInfo[BaseException]) -> str:
    """Return the error's message, checked to be one line."""
    text = str(err.value)
    assert "\n" not in text
    return text


# ----------------------------------------------------------------------------- readings


def gnss_csv(folder: Path, **columns: Any) -> tuple[Path, Path]:
    """Write a 20-fix GNSS CSV (columns overridable) and a config reading it."""
    n = 20
    data = {"t": np.arange(n) * 0.2, "lat": 45 + 1e-6 * np.arange(n), "lon": np.full(n, 9.0),
            "alt": np.full(n, 120.0), **columns}
    log = folder / "gnss.csv"
    pd.DataFrame(data).to_csv(log, index=False)
    cfg = folder / "config.yaml"
    cfg.write_text("sensors: {gnss: {kind: gnss, file: gnss.csv}}\n")
    return log, cfg


@pytest.mark.parametrize("column, value", [("lat", 91.0), ("lat", 1000.0), ("lon", -181.0)])
def test_latitude_or_longitude_out_of_range_is_refused(tmp_path, column, value) -> None:
    lat = 45 + 1e-6 * np.arange(20)
    lon = np.full(20, 9.0)
    if column == "lat":
        lat[4] = value
    else:
        lon[4] = value
    log, cfg = gnss_csv(tmp_path, lat=lat, lon=lon)
    with pytest.raises(LogReadError) as err:  # was exit 0 and a track 4,558 km away
        load_stream([log], load_config(cfg))
    assert f"gnss.csv: column {column} holds {value:g}" in one_line(err)


def test_an_absurd_reading_is_dropped_and_counted_naming_the_column(tmp_path) -> None:
    alt = np.full(20, 120.0)
    alt[7] = 1e308
    log, cfg = gnss_csv(tmp_path, alt=alt)
    gnss = load_stream([log], load_config(cfg))["gnss"]
    assert len(gnss) == 19 and gnss.drops.implausible == 1
    assert any("alt = 1e+308" in w and "dropped 1 of 20" in w for w in gnss.warnings)


def test_absurd_imu_cell_is_dropped_on_the_cli(tmp_path, monkeypatch, capsys) -> None:
    imu = tmp_path / "imu.csv"
    n = 50
    frame = pd.DataFrame({"t": np.arange(n) * 0.01, **{f"{a}_{x}": np.zeros(n) for a in
                                                       ("gyro", "accel") for x in "xyz"}})
    frame.loc[10, "gyro_x"] = 1e308
    frame.to_csv(imu, index=False)
    cfg = tmp_path / "config.yaml"
    cfg.write_text("sensors: {imu: {kind: imu, file: imu.csv}}\n")
    data = load_stream([imu], load_config(cfg))["imu"]
    assert len(data) == n - 1 and data.drops.implausible == 1  # was a "degenerate graph"


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (2.0, 0.0, 0.0, 0.0)])
def test_non_unit_pose_quaternion_is_refused(tmp_path, q) -> None:
    n = 10
    frame = pd.DataFrame({"t": np.arange(n) * 0.1, "x": np.arange(n) * 1.0, "y": np.zeros(n),
                          "z": np.zeros(n), "qw": np.ones(n), "qx": np.zeros(n),
                          "qy": np.zeros(n), "qz": np.zeros(n)})
    frame.loc[3, ["qw", "qx", "qy", "qz"]] = q
    log = tmp_path / "pose.csv"
    frame.to_csv(log, index=False)
    cfg = tmp_path / "config.yaml"
    cfg.write_text("sensors: {slam: {kind: pose, file: pose.csv}}\n")
    with pytest.raises(LogReadError, match="not unit quaternions") as err:
        load_stream([log], load_config(cfg))
    assert "pose.csv" in one_line(err) and "'slam'" in one_line(err)


def _fix_spec(covs: list[tuple[float, float, float]]) -> Spec:
    """NavSatFix messages with the given covariance diagonals (type 2: diagonal known)."""

    def build(ts: Any, i: int, ros1: bool) -> tuple[int, Any]:
        t = T0 + i * 200_000_000
        status = ts.types["sensor_msgs/msg/NavSatStatus"](0, 1)
        cov = np.diag(covs[i]).ravel()
        msg = ts.types["sensor_msgs/msg/NavSatFix"](header(ts, t, "gps", ros1), status,
                                                    45.0 + 1e-6 * i, 9.0, 120.0, cov, 2)
        return t + 1_000_000, msg

    return Spec("/gnss/fix", "sensor_msgs/msg/NavSatFix", len(covs), build)


def test_nan_zero_negative_gnss_variances_same_in_csv_and_ros(tmp_path) -> None:
    covs = [(0.09, 0.09, 0.25)] * 6 + [(math.nan, 0.09, 0.25), (0.0, 0.0, 0.0),
                                       (-1.0, 0.09, 0.25), (0.09, 0.0, 0.25)]
    ros = write(tmp_path / "fix.mcap", "mcap", (_fix_spec(covs),))
    from_ros = load_stream([ros])["gnss_fix"]
    folder = tmp_path / "csv"
    folder.mkdir()
    var = np.array(covs)
    log, cfg = gnss_csv(folder, t=np.arange(10) * 0.2, lat=45 + 1e-6 * np.arange(10),
                        lon=np.full(10, 9.0), alt=np.full(10, 120.0), var_e=var[:, 0],
                        var_n=var[:, 1], var_u=var[:, 2])
    from_csv = load_stream([log], load_config(cfg))["gnss"]
    for data in (from_ros, from_csv):
        assert len(data) == 10  # no fix dropped for its variance (CSV used to drop NaN rows)
        assert data.drops.default_covariance == 4
        v = data.values("var_e", "var_n", "var_u")
        assert np.isnan(v[6:9]).all() and v[9, 1] != v[9, 1] and v[9, 0] == 0.09
        assert any("4 of 10 readings carry no usable variance (NaN, inf, zero or negative"
                   in w for w in data.warnings)


def test_mcap_log_time_past_2_63_is_refused(tmp_path) -> None:
    from mcap.reader import make_reader
    from mcap.writer import Writer

    src = write(tmp_path / "ok.mcap", "mcap")
    late = tmp_path / "late.mcap"
    with src.open("rb") as f, late.open("wb") as g:
        w = Writer(g)
        w.start()
        ids: dict[int, int] = {}
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                     sid)
            w.add_message(ids[channel.id], msg.log_time + 2**63, msg.data, msg.publish_time)
        w.finish()
    with pytest.raises(LogReadError, match=r"at or past 2\^63 ns") as err:
        load_stream([late])  # start_s came out negative
    assert "late.mcap" in one_line(err)


# ----------------------------------------------------------------------------- config values


def sample_config(edit: str) -> dict[str, Any]:
    """Return the sample config with one Python edit applied to its dict ``d``."""
    d = yaml.safe_load((SAMPLE / "config.yaml").read_text())
    exec(edit, {"d": d})
    return d


@pytest.mark.parametrize("edit, key", [
    ("d['sensors']['wheels']['params']['wheelbase'] = -1.25",
     "sensors.wheels.params.wheelbase"),
    ("d['sensors']['imu']['rotation_rpy'] = [1e308, 0, 0]", "sensors.imu.rotation_rpy[0]"),
    ("d['sensors']['imu']['noise']['gyro'] = 1e300", "sensors.imu.noise.gyro"),
    ("d['keyframe_rate'] = 1e-9", "keyframe_rate"),
    ("d['sensors']['gnss']['position'] = [0, 0, 1e6]", "sensors.gnss.position[2]"),
])
def test_physically_impossible_config_values_are_refused(edit, key) -> None:
    with pytest.raises(ConfigError, match="out of range") as err:
        parse_config(sample_config(edit), "cfg.yaml")
    assert one_line(err).startswith(f"cfg.yaml: {key}: ")


def test_impossible_value_in_a_calibration_file_is_refused(tmp_path) -> None:
    config = load_config(SAMPLE / "config.yaml")
    cal = {"sensors": {"wheels": {"kind": "ackermann", "wheelbase": {"value": -1.0}}}}
    with pytest.raises(ConfigError, match=r"sensors\.wheels\.wheelbase\.value: -1 is out of range"):
        merge_calibration(config, cal)


@pytest.mark.parametrize("bad", [",", '"', "\n", "\x1b"])
def test_sensor_names_that_break_csv_are_refused_before_the_solve(bad) -> None:
    doc = {"sensors": {f"gn{bad}ss": {"kind": "gnss", "topic": "/fix"}}}
    with pytest.raises(ConfigError, match="sensor names become CSV columns") as err:
        parse_config(doc, "cfg.yaml")  # was pyarrow ArrowInvalid after the full solve
    assert "\n" not in str(err.value) and "\x1b" not in str(err.value)


def test_duplicate_yaml_key_is_an_error(tmp_path) -> None:
    cfg = tmp_path / "dup.yaml"
    cfg.write_text("keyframe_rate: 10\nsensors:\n  imu: {kind: imu, topic: /imu}\n"
                   "  imu: {kind: gnss, topic: /fix}\n")
    with pytest.raises(ConfigError, match=r"key 'imu' is given twice .*line 4"):
        load_config(cfg)


# ----------------------------------------------------------------------------- gates, diff


@pytest.fixture(scope="module")
def config():
    """The sample drive's config (wheels, gnss, imu, mag)."""
    return load_config(SAMPLE / "config.yaml")


def reference(tmp_path: Path, value: Any, sigma: Any = 0.001) -> Path:
    """Write a reference calibration whose wheels.k_speed entry is as given."""
    ref = tmp_path / "ref.yaml"
    ref.write_text(yaml.safe_dump({"sensors": {"wheels": {"kind": "ackermann", "k_speed": {
        "value": value, "sigma": sigma}}}}))
    return ref


@pytest.mark.parametrize("value, sigma, why", [
    (math.nan, 0.001, "expected finite numbers"), ([1.0, 2.0], 0.001, "not a number"),
    ([[1.0]], 0.001, "not a number"), ("abc", 0.001, "expected a number or a list"),
    (0.06, -1.0, "must not be negative"), (0.06, [0.1, 0.2], "not null or a number"),
])
def test_reference_is_checked_before_any_log_runs(tmp_path, config, value, sigma, why) -> None:
    ref = reference(tmp_path, value, sigma)
    with pytest.raises(GateError, match=why) as err:
        parse_gates([], ["wheels.k_speed=3sigma"], ref, config)
    assert "sensors.wheels.k_speed" in one_line(err)


@pytest.mark.parametrize("fail_on", [[""], ["  "], [","], ["gnss.whitened_rms>2", ""]])
def test_empty_fail_on_is_refused(config, fail_on) -> None:
    with pytest.raises(GateError, match="an empty rule"):  # silently disabled the gate
        parse_gates(fail_on, [], None, config)


def test_fail_on_parsing_is_linear_in_its_length(config) -> None:
    for text in (" " * 80_000, "gnss." + " " * 80_000 + ">1", "a" * 80_000 + "<"):
        tic = time.perf_counter()
        with pytest.raises(GateError):
            parse_rule(text, config)
        assert time.perf_counter() - tic < 0.5  # 80,000 spaces took 41 s


def test_diff_fail_above_needs_something_compared_and_a_number(tmp_path) -> None:
    fixed = {"sensors": {"w": {"kind": "ackermann", "k": {"value": 1.0, "sigma": None}}}}
    diffs = diff.compare(fixed, fixed)
    with pytest.raises(diff.DiffError, match="no parameter is compared"):
        diff.gate(diffs, 3.0)
    est = {"sensors": {"w": {"kind": "ackermann", "k": {"value": 1.0, "sigma": 0.1}}}}
    with pytest.raises(diff.DiffError, match="expected a number of sigmas"):
        diff.gate(diff.compare(est, est), math.nan)
    moved = {"sensors": {"w": {"kind": "ackermann", "k": {"value": 2.0, "sigma": 0.1}}}}
    with pytest.raises(GateFailed, match=r"w\.k differ by more than 3 sigma"):
        diff.gate(diff.compare(est, moved), 3.0)
    diff.gate(diff.compare(est, est), 3.0)  # compared and equal: passes


@pytest.mark.parametrize("text, key", [
    ("sensors: {w: {k: {value: abc, sigma: 0.1}}}\n", "sensors.w.k.value"),
    ("sensors: {w: {k: {value: [1, [2]], sigma: 0.1}}}\n", "sensors.w.k.value"),
    ("sensors: {w: {k: {value: 1.0, sigma: -0.1}}}\n", "sensors.w.k.sigma"),
])
def test_diff_refuses_tampered_values(tmp_path, monkeypatch, capsys, text, key) -> None:
    good = tmp_path / "a.yaml"
    good.write_text("sensors: {w: {k: {value: 1.0, sigma: 0.1}}}\n")
    bad = tmp_path / "b.yaml"
    bad.write_text(text)
    code, _, err = run_cli(monkeypatch, capsys, "diff", good, bad)
    assert code == 2 and len(err.strip().splitlines()) == 1  # was exit 0, "shape differs"
    assert f"b.yaml: {key}" in err


def test_a_stamp_days_from_the_rest_is_dropped(tmp_path) -> None:
    t = np.arange(20) * 0.2
    t[5] = -1.7e9  # a zeroed seconds field: 1970 among stamps of today
    log, cfg = gnss_csv(tmp_path, t=t)
    gnss = load_stream([log], load_config(cfg))["gnss"]  # was a 127 GiB keyframe allocation
    assert len(gnss) == 19 and gnss.drops.implausible == 1
    assert any("days from the median" in w for w in gnss.warnings)


def test_sensors_days_apart_are_refused(tmp_path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    log_a, _ = gnss_csv(a)
    log_b, _ = gnss_csv(b, t=3 * 86_400 + np.arange(20) * 0.2)
    (tmp_path / "c.yaml").write_text("sensors: {g1: {kind: gnss, file: a/gnss.csv}, "
                                     "g2: {kind: gnss, file: b/gnss.csv}}\n")
    with pytest.raises(LogReadError, match=r"stamps span 3 days \(g1 starts") as err:
        load_stream([log_a, log_b], load_config(tmp_path / "c.yaml"))
    one_line(err)
