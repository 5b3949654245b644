"""Built-in quality checks (issue 13 items 4 and 5): exit 1 with the failed check named first.

Each case is a simulated drive: a solve stopped after one iteration, fixes that jump, a config
whose Ackermann gain starts three times off, an IMU-only log of a car driving its circles.
"""

from __future__ import annotations

import copy
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import yaml
from cliutil import run_cli
from handheld import handheld_stream
from husky_log import HUSKY_CONFIG

from roamcal import checks, sim
from roamcal.attitude.motion import horizontal_motion
from roamcal.io import writer
from roamcal.solution import ParamEstimate


def _drive(folder: Path, edit=None, drop: tuple[str, ...] = (), **options) -> tuple[Path, Path]:
    """Write a 30 s simulated drive (MCAP) and its config, the config edited by ``edit``."""
    result = sim.simulate(sim.SimOptions(duration_s=30.0, seed=4, **options))
    for name in drop:
        result.stream.sensors.pop(name)
    log = writer.write_log(folder / "drive.mcap", result.stream, "mcap",
                           frame_ids=sim.frame_ids(result.options))
    config = copy.deepcopy(result.config)
    for name in drop:
        config["sensors"].pop(name)
    if edit is not None:
        edit(config)
    (folder / "config.yaml").write_text(yaml.safe_dump(config))
    return log, folder / "config.yaml"


def _failed(out: Path) -> list[dict]:
    """Return calibration.yaml's failed checks, asserting they come first in the file."""
    doc = yaml.safe_load((out / "calibration.yaml").read_text())
    assert next(iter(doc)) == "checks"
    return doc["checks"]["failed"]


def _one_iteration(config: dict) -> None:
    config["solver"] = {"max_iterations": 1}


def test_not_converged_exits_1_with_outputs_and_accept_checks_gives_0(tmp_path, monkeypatch,
                                                                     capsys) -> None:
    """One LM iteration: exit 1, every file written, the check named first; accepted: exit 0."""
    log, config = _drive(tmp_path, _one_iteration)
    out = tmp_path / "out"
    code, stdout, err = run_cli(monkeypatch, capsys, "calibrate", log, "-c", config, "--out", out)
    assert code == 1, err
    assert "quality gate failed" in err and "converged solver" in err
    assert stdout.lstrip().startswith("built-in quality checks FAILED")
    assert [f["check"] for f in _failed(out)] == ["converged"]
    for name in ("trajectory.csv", "residuals.json", "report.html", "estimate.mcap"):
        assert (out / name).exists()
    assert "built-in quality checks FAILED" in (out / "report.html").read_text()
    code, stdout, err = run_cli(monkeypatch, capsys, "calibrate", str(log), "-c", str(config),
                                "--out", str(out), "--force", "--accept-checks", "--json")
    assert code == 0, err
    summary = json.loads(stdout)
    assert next(iter(summary)) == "checks" and summary["checks"]["status"] == "accepted"
    assert summary["checks"]["failed"][0]["check"] == "converged"
    doc = yaml.safe_load((out / "calibration.yaml").read_text())
    assert doc["checks"]["status"] == "accepted" and doc["checks"]["failed"]


def test_many_downweighted_fixes_fail_the_gnss_sensor(tmp_path, monkeypatch, capsys) -> None:
    """A third of the fixes jump 5 m (17 sigma): the kernel down-weights them, the check fails."""
    log, config = _drive(tmp_path, gnss_outliers=50, gnss_outlier_m=5.0)
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", log, "-c", config, "--out", out)
    assert code == 1, err
    failed = [f for f in _failed(out) if f["check"] == "downweighted"]
    assert [f["sensor"] for f in failed] == ["gnss"] and failed[0]["value"] > 0.2
    res = json.loads((out / "residuals.json").read_text())["sensors"]["gnss"]
    assert res["downweighted"] / res["count"] == pytest.approx(failed[0]["value"])


def test_gain_far_from_its_initial_value_fails_physical_range(tmp_path, monkeypatch,
                                                              capsys) -> None:
    """k_speed starts at 3x the truth (a unit slip): the solve finds the truth, 1/3 of it."""
    def slip(config: dict) -> None:
        config["sensors"]["wheels"]["params"]["k_speed"] *= 3.0  # prior sigma 0.5: loose

    log, config = _drive(tmp_path, slip)
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", log, "-c", config, "--out", out)
    assert code == 1, err
    failed = [f for f in _failed(out) if f["check"] == "physical_range"]
    assert [(f["sensor"], f["parameter"]) for f in failed] == [("wheels", "k_speed")]
    assert failed[0]["value"] == pytest.approx(0.0584, rel=0.02)
    assert "initial value" in failed[0]["limit"]


def _failed_calibration(tmp_path: Path, monkeypatch, capsys) -> tuple[Path, Path, Path]:
    """A drive whose calibration fails physical_range (k_speed 3x): (log, config, cal dir)."""
    def slip(config: dict) -> None:
        config["sensors"]["wheels"]["params"]["k_speed"] *= 3.0

    log, config = _drive(tmp_path, slip)
    cal = tmp_path / "cal"
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", log, "-c", config, "--out", cal)
    assert code == 1, err
    return log, config, cal


@pytest.mark.slow  # three CLI runs; the pure rule is tested in the fast loop below
def test_track_inherits_a_calibration_that_failed_its_checks(tmp_path, monkeypatch,
                                                             capsys) -> None:
    """A calibration that failed physical_range gives track exit 1 (`calibration file`)."""
    log, _, cal = _failed_calibration(tmp_path, monkeypatch, capsys)
    out = tmp_path / "track"
    code, _, err = run_cli(monkeypatch, capsys, "track", log, "--calibration",
                           cal / "calibration.yaml", "--out", out)
    assert code == 1, err
    assert "calibration file" in err and "physical_range wheels.k_speed" in err
    doc = json.loads((out / "track.json").read_text())
    assert [f["check"] for f in doc["checks"]["failed"]] == ["calibration"]
    assert (out / "trajectory.csv").exists()
    code, _, err = run_cli(monkeypatch, capsys, "track", log, "--calibration",
                           cal / "calibration.yaml", "--out", out, "--force", "--accept-checks")
    assert code == 0, err


def test_only_an_unaccepted_failed_calibration_fails_the_track() -> None:
    failed = {"check": "physical_range", "sensor": "wheels", "parameter": "k_speed"}
    out = checks.calibration_failures({"checks": {"status": "failed", "failed": [failed]}},
                                      "cal.yaml")
    assert len(out) == 1 and out[0].check is checks.Check.CALIBRATION
    assert "cal.yaml" in out[0].message and "physical_range wheels.k_speed" in out[0].message
    for status in ("passed", "accepted"):
        doc = {"checks": {"status": status, "failed": [failed] if status != "passed" else []}}
        assert checks.calibration_failures(doc, "cal.yaml") == []
    assert checks.calibration_failures({}, "old.yaml") == []  # a file from before the checks
    # read back from track.json (batch's JUnit names, the report), it is named as track named it
    assert checks.entry_subject(out[0].as_dict()) == out[0].subject == "file"
    assert checks.entry_subject(failed) == "wheels.k_speed"


@pytest.mark.slow
def test_batch_track_inherits_the_failed_calibration_and_an_accepted_one_passes(
        tmp_path, monkeypatch, capsys) -> None:
    log, config, cal = _failed_calibration(tmp_path, monkeypatch, capsys)
    code, _, err = run_cli(monkeypatch, capsys, "batch", log, "-c", config, "--out",
                           tmp_path / "batch", "--track", "--calibration",
                           cal / "calibration.yaml", "--jobs", "1")
    assert code == 1, err
    summary = json.loads((tmp_path / "batch" / "summary.json").read_text())
    assert "\"check\": \"calibration\"" in json.dumps(summary["logs"]), summary["logs"]
    # a calibration whose failures were accepted at calibrate carries nothing over
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", log, "-c", config, "--out", cal,
                           "--force", "--accept-checks")
    assert code == 0, err
    code, _, err = run_cli(monkeypatch, capsys, "track", log, "--calibration",
                           cal / "calibration.yaml", "--out", tmp_path / "track", "--force")
    assert code == 0, err


def _param(name: str, value, sensor: str = "mag") -> ParamEstimate:
    value = np.asarray(value, float)
    return ParamEstimate(sensor, name, value, np.full(value.shape, 0.01), "uT", True)


def test_soft_iron_reflection_and_hard_iron_beyond_the_field_are_not_physical() -> None:
    """The Phidgets bag's figures: det < 0 soft iron, 360 uT hard iron on a 40 uT field."""
    from roamcal.config import parse_config

    cfg = parse_config({"sensors": {"mag": {"kind": "magnetometer", "topic": "/mag",
                                            "estimate": ["hard_iron", "soft_iron", "field"]}}})
    soft = np.diag([1.9, 2.2, -7.5])
    params = [_param("hard_iron", [36.0, -136.0, 335.0]), _param("soft_iron", soft),
              _param("field", [0.0, 5.7, -39.6])]
    sol = type("S", (), {"params": params})()
    found, seen = checks.physical_ranges(sol, cfg)  # type: ignore[arg-type]
    assert seen == ["mag.hard_iron", "mag.soft_iron"]  # the field has no physical range here
    assert [(f.parameter, f.limit) for f in found] == [
        ("hard_iron", "< 40.01 (|field|)"), ("soft_iron", "det > 0, condition number <= 10")]
    params[1] = _param("soft_iron", np.diag([1.0, 1.0, 12.0]))  # det > 0, cond 12
    assert len(checks.physical_ranges(sol, cfg)[0]) == 2  # type: ignore[arg-type]
    params[1] = _param("soft_iron", np.diag([1.02, 0.97, 1.01]))
    params[0] = _param("hard_iron", [3.0, -2.0, 1.5])
    assert checks.physical_ranges(sol, cfg)[0] == []  # type: ignore[arg-type]


@pytest.mark.slow
def test_batch_counts_a_failed_check_as_a_gate_failure_in_summary_and_junit(tmp_path) -> None:
    """The same one-iteration log in a batch: exit 1, the check named in summary and JUnit."""
    from click.testing import CliRunner

    from roamcal.cli import cli

    log, config = _drive(tmp_path, _one_iteration)
    junit = tmp_path / "junit.xml"
    result = CliRunner().invoke(cli, ["batch", str(log), "-c", str(config), "--out",
                                      str(tmp_path / "b"), "--jobs", "1", "--junit", str(junit)])
    assert result.exit_code == 1, result.output
    entry = json.loads((tmp_path / "b" / "summary.json").read_text())["logs"][0]
    assert entry["status"] == "gate_failed" and entry["checks"][0]["check"] == "converged"
    cases = {c.get("name"): c for c in ET.parse(junit).iter("testcase")}
    failure = cases["check converged solver"].find("failure")
    assert failure is not None and failure.get("type") == "QualityCheckFailed"
    result = CliRunner().invoke(cli, ["batch", str(log), "-c", str(config), "--out",
                                      str(tmp_path / "b"), "--jobs", "1", "--force",
                                      "--accept-checks"])
    assert result.exit_code == 0, result.output
    entry = json.loads((tmp_path / "b" / "summary.json").read_text())["logs"][0]
    assert entry["status"] == "ok" and entry["checks"][0]["accepted"] is True


def test_imu_only_car_log_needs_a_position_source(tmp_path, monkeypatch, capsys) -> None:
    """A car's drive without GNSS, wheels and magnetometer: exit 1 naming position_source,
    and nothing points the user to the attitude-only graph as the way to calibrate it."""
    log, _ = _drive(tmp_path, drop=("gnss", "wheels", "mag"))
    out = tmp_path / "out"
    code, stdout, err = run_cli(monkeypatch, capsys, "calibrate", str(log), "--out", str(out))
    assert code == 1, err
    failed = _failed(out)
    assert (failed[0]["check"], failed[0]["sensor"]) == ("position_source", "imu_data")
    assert "a position source is needed" in failed[0]["message"]
    assert "position_source imu_data" in stdout.splitlines()[1]
    text = stdout + err
    assert "use the attitude-only" not in text and "calibrates attitude-only" not in text


def test_hand_held_sensor_is_not_taken_for_a_vehicle() -> None:
    """A hand-held IMU turned through many orientations: no sustained horizontal force."""
    stream, _ = handheld_stream(duration=40.0)
    motion = horizontal_motion(stream["imu"])
    assert not motion.vehicle_like and motion.seconds == 0.0


REAL = Path(__file__).resolve().parents[2] / "shared/data/real"


@pytest.mark.slow
@pytest.mark.parametrize(("log", "config"), [("husky_gps_imu_odom.bag", HUSKY_CONFIG),
                                             ("phidgets_imu_mag_nan.bag", None)])
def test_real_logs_give_physical_results_or_a_named_check(log, config) -> None:
    """Every estimated value is inside its physical range unless a check names it, and a
    sensor with more than 20 % of its readings down-weighted is named too."""
    from roamcal import pipeline
    from roamcal.config import parse_config
    from roamcal.models import SPECS

    if not (REAL / log).exists():
        pytest.skip("real log absent")
    result = pipeline.calibrate([REAL / log], None if config is None else parse_config(config))
    named = {(f.check.value, f.sensor, (f.parameter or "").split("[")[0])
             for f in result.checks.failed}
    sol = result.solution
    for p in sol.params:
        phys = SPECS[result.config.sensors[p.sensor].kind].param(p.name).physical
        if p.estimated and phys is not None and not (phys.relative or phys.below_field
                                                     or phys.max_condition):
            inside = np.all((np.asarray(p.value) >= phys.lo) & (np.asarray(p.value) <= phys.hi))
            assert inside or ("physical_range", p.sensor, p.name) in named, p.key
    for name, r in sol.residuals.items():
        share = r.downweighted / max(1, len(r.table))
        assert share <= 0.2 or ("downweighted", name, "") in named, name


def test_an_odometry_scale_far_from_1_names_slip_as_well_as_units() -> None:
    """The Jackal's skid steer turns at a fifth of its wheels' yaw rate: say so, not only units."""
    from roamcal.config import parse_config

    cfg = parse_config({"sensors": {"odom": {"kind": "odometry", "topic": "/odom",
                                             "estimate": ["yaw_rate_scale"]}}})
    sol = type("S", (), {"params": [ParamEstimate("odom", "yaw_rate_scale", np.asarray(0.1976),
                                                  np.asarray(5e-4), "1", True)]})()
    found, seen = checks.physical_ranges(sol, cfg)  # type: ignore[arg-type]
    assert seen == ["odom.yaw_rate_scale"] and len(found) == 1
    assert "slip" in found[0].message and "units" in found[0].message
    assert "--accept-checks" in found[0].message


def test_a_diff_drive_track_far_from_its_initial_value_names_skid_steer() -> None:
    from roamcal.config import parse_config

    cfg = parse_config({"sensors": {"diff": {"kind": "diff_drive", "topic": "/joint_states",
                                             "params": {"track_width": 0.5},
                                             "estimate": ["track_width"]}}})
    sol = type("S", (), {"params": [ParamEstimate("diff", "track_width", np.asarray(1.2),
                                                  np.asarray(0.01), "m", True)]})()
    found, _ = checks.physical_ranges(sol, cfg)  # type: ignore[arg-type]
    assert len(found) == 1 and "skid-steered" in found[0].message
