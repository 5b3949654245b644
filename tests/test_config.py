"""Config validation: every wrong config gives one line naming the file, the key and the fix."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from cliutil import run_main

from roamcal.config import (
    Datum,
    calibration_datum,
    closest,
    default_estimate,
    did_you_mean,
    dump_config,
    load_calibration,
    load_config,
    merge_calibration,
    parse_config,
    sensor_entries,
)
from roamcal.errors import ConfigError
from roamcal.models import SPECS
from roamcal.stream import SensorKind

GOOD = """\
datum: {lat: 45.5, lon: 9.2, alt: 120.0}
keyframe_rate: 10
solver: {max_iterations: 50}
sensors:
  imu:
    kind: imu
    topic: /imu/data
    position: [0.96, -0.03, 0.90]
    rotation_rpy: [0, 0, 1.5707963]
    noise: {gyro: 2.0e-3}
    estimate: [gyro_bias]
  gps:
    kind: gnss
    file: gps.csv
    columns: {t: Time, x: X, y: Y, z: Z}
    units: {t: ms, position: cm}
    position: [0.70, -0.46, 0.88]
    estimate: [lever_arm]
  mag:
    kind: magnetometer
    topic: /imu/mag
    params:
      soft_iron: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
      hard_iron: {value: [1.0e-6, 0, 0], sigma: [1.0e-6, 1.0e-6, 1.0e-6]}
    estimate: [hard_iron, soft_iron]
  car:
    kind: ackermann
    topic: /vehicle/ackermann
    units: {steer: deg}
    params: {k_speed: 0.0584, k_steer: -0.5622, steer_offset: -0.006, wheelbase: 1.25}
    estimate: [k_speed, k_steer, steer_offset]
"""


def write(tmp_path: Path, text: str, name: str = "config.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_good_config_loads_with_defaults_filled_in(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, GOOD))
    assert cfg.datum is not None and cfg.datum.lat == 45.5
    assert cfg.solver.max_iterations == 50 and cfg.keyframe_rate == 10.0
    assert cfg.sensors["imu"].kind == SensorKind.IMU
    assert cfg.sensors["imu"].params["rotation_rpy"] == [0, 0, 1.5707963]
    assert cfg.sensors["gps"].param("lever_arm") == [0.70, -0.46, 0.88]  # from position
    assert cfg.sensors["gps"].robust == "huber"
    assert cfg.sensors["mag"].params["hard_iron"] == [1e-6, 0, 0]
    assert cfg.sensors["car"].param("wheelbase") == 1.25
    assert cfg.sensors["imu"].param("gyro_bias") == [0.0, 0.0, 0.0]  # the kind's default
    assert len(cfg.sha256) == 64


def test_effective_config_reloads_to_the_same_config(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, GOOD))
    again = load_config(write(tmp_path, dump_config(cfg), "used.yaml"))
    assert again.to_dict() == cfg.to_dict()
    assert again.to_dict()["sensors"]["imu"]["noise"]["gyro"] == 2.0e-3


def with_sensor(entry: str) -> str:
    return f"sensors:\n  s:\n    {entry}\n"


BAD = [
    # (config text, key path in the message, what the message says)
    ("sensor:\n  imu: {kind: imu}\n", "sensor", "unknown key (did you mean 'sensors'?)"),
    ("keyframe_rte: 5\nsensors:\n  a: {kind: pose}\n", "keyframe_rte",
     "did you mean 'keyframe_rate'?"),
    (with_sensor("kind: imus"), "sensors.s.kind", "unknown kind 'imus' (did you mean 'imu'?)"),
    (with_sensor("{topic: /imu}"), "sensors.s.kind", "missing; expected one of imu, gnss"),
    (with_sensor("{kind: imu, positon: [0, 0, 0]}"), "sensors.s.positon",
     "did you mean 'position'?"),
    (with_sensor("{kind: imu, position: 0.5}"), "sensors.s.position",
     "expected a list of 3 numbers [x, y, z], got 0.5"),
    (with_sensor("{kind: imu, position: [1, 2]}"), "sensors.s.position", "list of 3 numbers"),
    (with_sensor("{kind: imu, position: [1, 2, up]}"), "sensors.s.position[2]",
     "expected a number, got 'up'"),
    (with_sensor("{kind: imu, units: {gyro: degs}}"), "sensors.s.units.gyro",
     "unknown unit 'degs' (did you mean 'deg/s'?); expected one of rad/s, deg/s"),
    (with_sensor("{kind: magnetometer, units: {mag: microtesla}}"), "sensors.s.units.mag",
     "expected one of T, mT, uT"),
    (with_sensor("{kind: imu, units: {mag: uT}}"), "sensors.s.units.mag",
     "unknown key; expected one of gyro, accel"),
    (with_sensor("{kind: imu, estimate: [gyro_bais]}"), "sensors.s.estimate[0]",
     "unknown parameter 'gyro_bais' (did you mean 'gyro_bias'?) for kind imu"),
    (with_sensor("{kind: pose, estimate: [lever_arn]}"), "sensors.s.estimate[0]",
     "unknown parameter 'lever_arn' (did you mean 'lever_arm'?) for kind pose"),
    (with_sensor("{kind: imu, planar: true}"), "sensors.s.planar",
     "on a sensor of kind: pose"),
    (with_sensor("{kind: imu, estimate: gyro_bias}"), "sensors.s.estimate",
     "expected a list of parameter names"),
    (with_sensor("{kind: gnss, estimate: [lever_arm, lever_arm]}"), "sensors.s.estimate[1]",
     "listed twice"),
    (with_sensor("{kind: magnetometer, params: {soft_iron: [[1, 0], [0, 1]]}}"),
     "sensors.s.params.soft_iron", "expected shape [3, 3]"),
    (with_sensor("{kind: magnetometer, params: {soft_iron: [[1, 0, 0], [0, 1]]}}"),
     "sensors.s.params.soft_iron", "expected a 3x3 matrix as nested rows"),
    (with_sensor("{kind: gnss, params: {lever_arm: [0.1, 0.2]}}"), "sensors.s.params.lever_arm",
     "expected shape [3], got [0.1, 0.2]"),
    (with_sensor("{kind: ackermann, params: {k_speed: [1, 2]}}"), "sensors.s.params.k_speed",
     "expected a number"),
    (with_sensor("{kind: ackermann, params: {k_speed: fast}}"), "sensors.s.params.k_speed",
     "expected a number, got 'fast'"),
    (with_sensor("{kind: ackermann, params: {wheelbas: 1.2}}"), "sensors.s.params.wheelbas",
     "did you mean 'wheelbase'?"),
    (with_sensor("{kind: ackermann, noise: {speed: -0.1}}"), "sensors.s.noise.speed",
     "expected a positive finite number"),
    (with_sensor("{kind: imu, topic: /imu, file: imu.csv}"), "sensors.s",
     "either topic: (a bag/MCAP source) or file: (a CSV), not both"),
    (with_sensor("{kind: gnss, file: g.csv, columns: {x: X, y: Y, z: Z}}"),
     "sensors.s.columns.t", "name the CSV column that holds the time"),
    (with_sensor("{kind: gnss, file: g.csv, columns: {t: T, x: X, y: Y}}"),
     "sensors.s.columns", "maps no complete column set for kind gnss"),
    (with_sensor("{kind: gnss, file: g.csv, columns: {t: T, lattitude: LAT}}"),
     "sensors.s.columns.lattitude", "unknown key; expected one of t, lat, lon, alt"),
    (with_sensor("{kind: gnss, file: g.csv, delimiter: '|'}"), "sensors.s.delimiter",
     "expected ',', ';', a tab or 'whitespace'"),
    (with_sensor("{kind: gnss, robust: tukey}"), "sensors.s.robust",
     "expected one of none, huber, cauchy"),
    ("datum: {lat: 95, lon: 0, alt: 0}\n" + with_sensor("{kind: pose}"), "datum",
     "lat must be in [-90, 90]"),
    ("datum: {lat: 45}\n" + with_sensor("{kind: pose}"), "datum",
     "expected 'auto' or {lat, lon, alt}"),
    ("keyframe_rate: 0\n" + with_sensor("{kind: pose}"), "keyframe_rate",
     "expected a positive finite number"),
    ("solver: {verbose: 'no'}\n" + with_sensor("{kind: pose}"), "solver.verbose",
     "expected true or false"),
    ("solver: {max_iterations: 2.5}\n" + with_sensor("{kind: pose}"), "solver.max_iterations",
     "expected a whole number"),
    ("datum: auto\n", "sensors", "expected at least one sensor"),
    ("sensors: [imu, gps]\n", "sensors", "expected a mapping, got list"),
]


@pytest.mark.parametrize(("text", "key", "message"), BAD,
                         ids=[f"{i:02d}-{b[1]}" for i, b in enumerate(BAD)])
def test_wrong_config_names_file_key_and_expectation(tmp_path: Path, text: str, key: str,
                                                     message: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: {key}: "), msg
    assert message in msg
    assert "\n" not in msg
    assert err.value.key == key and err.value.path == str(path)


def test_bad_yaml_syntax_gives_line_number(tmp_path: Path) -> None:
    path = write(tmp_path, "sensors:\n  imu:\n    kind: imu\n    position: [0, 0, 0\n"
                           "  gps:\n    kind: gnss\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: not valid YAML at line 5")
    assert "\n" not in msg


def test_missing_config_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match=r"nope\.yaml: no such config file"):
        load_config(path)


def test_parse_config_accepts_a_calibration_entry_as_initial_value() -> None:
    doc = yaml.safe_load(with_sensor("{kind: ackermann, params: {k_speed: {value: 0.06, "
                                     "sigma: 0.001}}}"))
    assert parse_config(doc).sensors["s"].param("k_speed") == pytest.approx(0.06)


def _commands_taking_a_config() -> dict[str, list[str]]:
    """Commands with --config, each with its other required options (given a dummy file)."""
    import click

    from roamcal.cli import cli

    out: dict[str, list[str]] = {}
    for name, cmd in sorted(cli.commands.items()):
        if not any(p.name == "config_path" for p in cmd.params):
            continue
        out[name] = [p.opts[0] for p in cmd.params
                     if isinstance(p, click.Option) and p.required and p.name != "config_path"]
    return out


def test_cli_exits_2_with_one_line_on_a_bad_config(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # nothing may land in the caller's folder
    commands = _commands_taking_a_config()
    if not commands:
        pytest.skip("no roamcal command takes --config yet")
    bad = write(tmp_path, "sensors:\n  imu: {kind: imu, file: imu.csv, units: {gyro: degs}}\n")
    log = write(tmp_path, "t,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z\n0,0,0,0,0,0,9.8\n",
                "imu.csv")
    dummy = write(tmp_path, "x: 1\n", "dummy.yaml")
    for command, required in commands.items():  # in-process: the next test runs a process
        extra = [a for opt in required for a in (opt, str(dummy))]
        code, _, err = run_main(command, "--config", bad, *extra, log)
        assert code == 2, (command, err)
        assert "Traceback" not in err
        assert "sensors.imu.units.gyro" in err and str(bad.name) in err


def test_cli_main_turns_a_config_error_into_exit_2_and_one_line(tmp_path: Path) -> None:
    """Run the real entry point in a process, with a command that only loads the config."""
    bad = write(tmp_path, with_sensor("{kind: imu, position: 0.5}"))
    code = ("import click\nfrom roamcal import cli\nfrom roamcal.config import load_config\n"
            "@cli.cli.command('check-config')\n@click.argument('path')\n"
            "def check(path):\n    load_config(path)\n"
            "cli.main()\n")
    proc = subprocess.run([sys.executable, "-c", code, "check-config", str(bad)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0] == (f"roamcal: error: {bad}: sensors.s.position: expected a list of 3 "
                        f"numbers [x, y, z], got 0.5")


def test_config_reference_matches_the_code() -> None:
    """docs/config.md's per-kind tables are generated from SPECS; they must be current."""
    import importlib.util

    script = Path(__file__).resolve().parents[1] / "docs" / "gen_config_doc.py"
    spec = importlib.util.spec_from_file_location("gen_config_doc", script)
    assert spec is not None and spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = gen.DOC.read_text(encoding="utf-8")
    assert gen.updated(text) == text, "run: python docs/gen_config_doc.py"
    for kind in SensorKind:
        assert f"### `{kind.value}`" in text


def test_importing_the_config_loads_neither_gtsam_nor_pandas() -> None:
    """The config and the model specs it validates against load fast: no GTSAM, no pandas.

    roamcal.models must reach SensorKind through roamcal.kinds, not roamcal.stream (pandas),
    and import gtsam only inside the functions that build factors.
    """
    code = ("import sys, roamcal.config\n"
            "print(' '.join(m for m in ('gtsam', 'pandas') if m in sys.modules))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, check=True)
    assert proc.stdout.split() == [], f"importing roamcal.config loads {proc.stdout.strip()}"


def test_did_you_mean_suggests_only_a_close_name() -> None:
    assert did_you_mean("lever_arn", ("lever_arm", "position")) == " (did you mean 'lever_arm'?)"
    assert did_you_mean("xyz", ("lever_arm", "position")) == ""
    assert closest("Gyro Y (deg/s)", ["Gyroscope Y (deg/s)", "Time (s)"]) == "Gyroscope Y (deg/s)"


def test_default_estimate_is_one_table() -> None:
    assert default_estimate(SensorKind.IMU) == ("gyro_bias", "accel_bias")
    assert default_estimate(SensorKind.IMU, attitude_only=True)[-1] == "gyro_scale"
    assert "field" in default_estimate(SensorKind.MAGNETOMETER)
    assert default_estimate(SensorKind.MAGNETOMETER, known=("field",)) == ("hard_iron",
                                                                           "soft_iron")
    for kind in SensorKind:  # every default names a parameter of its kind
        assert set(default_estimate(kind, attitude_only=True)) <= set(SPECS[kind].param_names)


CALIBRATION = {"datum": {"lat": 45.0, "lon": 9.0, "alt": 100.0},
               "sensors": {"wheels": {"kind": "ackermann",
                                      "k_speed": {"value": 0.06, "sigma": 1e-4,
                                                  "estimated": True},
                                      "wheelbase": {"value": 1.3, "sigma": None,
                                                    "estimated": False}},
                           "gone": {"kind": "imu", "gyro_bias": {"value": [0, 0, 0]}}}}


@pytest.mark.parametrize(("text", "what", "message"), [
    (None, "calibration", "no such calibration file"),
    ("sensors: [a\n", "calibration", "not valid YAML at line 2"),
    ("- 1\n- 2\n", "calibration", "sensors: not a calibration file: expected a top-level "
                                  "'sensors:' mapping"),
    (b"\xff\xfe\xfa", "reference calibration", "not valid YAML"),
    (None, "reference calibration", "no such reference calibration file"),
])
def test_calibration_reader_names_the_file(tmp_path: Path, text: str | bytes | None, what: str,
                                           message: str) -> None:
    path = tmp_path / "cal.yaml"
    if isinstance(text, bytes):
        path.write_bytes(text)
    elif text is not None:
        path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_calibration(path, what=what)
    msg = str(err.value)
    assert msg.startswith(f"{path}: ") and message in msg and "\n" not in msg


def test_merge_takes_values_and_the_datum_is_read(tmp_path: Path) -> None:
    path = tmp_path / "calibration.yaml"
    path.write_text(yaml.safe_dump(CALIBRATION))
    cfg = parse_config({"sensors": {"wheels": {"kind": "ackermann", "topic": "/w"}}})
    merged, skipped = merge_calibration(cfg, path)
    assert merged.sensors["wheels"].param("k_speed") == pytest.approx(0.06)
    assert merged.sensors["wheels"].param("wheelbase") == pytest.approx(1.3)
    assert skipped == ["gone.gyro_bias"]
    only, _ = merge_calibration(cfg, load_calibration(path), estimated_only=True)
    assert only.sensors["wheels"].param("wheelbase") == cfg.sensors["wheels"].param("wheelbase")
    assert calibration_datum(CALIBRATION) == Datum(45.0, 9.0, 100.0)
    assert calibration_datum({"datum": None, "sensors": {}}) is None
    assert set(sensor_entries(CALIBRATION)) == {"wheels", "gone"}


def test_solver_verbose_prints_one_line_per_lm_iteration(capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    from dataclasses import replace

    from roamcal.config import SolverConfig
    from roamcal.sim import SimOptions, simulate
    from roamcal.vehicle.calibrate import calibrate

    sim = simulate(SimOptions(duration_s=15.0, seed=3))
    quiet = parse_config(sim.config)
    assert quiet.solver.verbose is False
    calibrate(sim.stream, quiet)
    assert "LM iteration" not in capsys.readouterr().err
    loud = replace(quiet, solver=SolverConfig(verbose=True))
    sol = calibrate(sim.stream, loud)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "LM iteration" in ln]
    assert len(lines) >= sol.solver.iterations
    assert lines[0].startswith("roamcal: LM iteration 1: error ")
