"""Quality gates: rules parse as documented, fail and pass as specified, typos are caught early."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from roamcal.batch.gates import Drift, GateError, Rule, check, parse_drift, parse_gates, parse_rule
from roamcal.config import Config, parse_config

CONFIG = """
sensors:
  imu: {kind: imu, topic: /imu, estimate: [gyro_bias]}
  gnss: {kind: gnss, topic: /fix, estimate: [lever_arm]}
  mag: {kind: magnetometer, topic: /mag, estimate: [hard_iron, soft_iron]}
  wheels: {kind: ackermann, topic: /odo, fields: {speed: speed, steer: steer},
           estimate: [k_speed, k_steer]}
"""

REFERENCE = {"sensors": {
    "wheels": {"k_speed": {"value": 0.0600, "sigma": 0.0001}, "steer_offset": {"value": 0.0}},
    "gnss": {"lever_arm": {"value": [0.70, -0.40, 1.20], "sigma": 0.0}},
}}


@pytest.fixture
def config() -> Config:
    return parse_config(yaml.safe_load(CONFIG), "cfg.yaml")


def outputs(k_speed: float = 0.0601, k_sigma: float = 2e-4, gyro_sigma: tuple = (1e-5, 2e-5, 3e-4),
            gnss_wrms: float = 1.1, lever: tuple = (0.71, -0.41, 1.25)) -> dict[str, Any]:
    """Return the documents a run's calibration.yaml and residuals.json hold."""
    return {
        "calibration": {"sensors": {
            "wheels": {"k_speed": {"value": k_speed, "sigma": k_sigma, "unit": "m/s per unit"},
                       "k_steer": {"value": -0.5, "sigma": 1e-3},
                       "wheelbase": {"value": 1.25, "sigma": None}},
            "imu": {"gyro_bias": {"value": [0.004, -0.003, 0.002], "sigma": list(gyro_sigma)}},
            "gnss": {"lever_arm": {"value": list(lever), "sigma": [0.02, 0.02, 0.1]}},
            "mag": {"soft_iron": {"value": [[1.0, 0.03, 0.0], [0.03, 0.97, 0.0], [0, 0, 1]],
                                  "sigma": [[1e-3] * 3] * 3}},
        }},
        "residuals": {"sensors": {
            "gnss": {"count": 150, "rms": 0.31, "whitened_rms": gnss_wrms,
                     "components": {"e": {"rms": 0.2, "whitened_rms": 0.7},
                                    "u": {"rms": 0.5, "whitened_rms": 2.5}}},
            "wheels": {"count": 1500, "rms": 0.02, "whitened_rms": 0.6},
        }},
    }


def verdict(rule: Rule | Drift, out: dict[str, Any]) -> bool:
    [res] = check([rule], "drive", out)
    return res.passed


@pytest.mark.parametrize(("text", "passes"), [
    ("gnss.whitened_rms>2", True),
    ("gnss.whitened_rms>1", False),
    ("gnss.whitened_rms>=1.1", False),
    ("gnss.whitened_rms<0.5", True),
    ("wheels.k_speed.sigma>0.001", True),
    ("wheels.k_speed.sigma>1e-4", False),
    ("wheels.k_speed<0.05", True),
    ("wheels.k_speed.value>0.06", False),
    ("imu.gyro_bias[0].sigma>1e-4", True),
    ("imu.gyro_bias[2].sigma>1e-4", False),
    ("imu.gyro_bias.sigma>1e-4", False),  # without an index every element is checked
    ("imu.gyro_bias.sigma>1e-3", True),
    ("mag.soft_iron[0][1]>0.05", True),
    ("mag.soft_iron[0][1]>0.02", False),
    ("gnss.u.whitened_rms>2", False),  # one component's statistic
    ("gnss.e.whitened_rms>2", True),
    ("wheels.count<1000", True),
    (" gnss.whitened_rms > 2 ", True),
])
def test_fail_on_rules_pass_and_fail(config: Config, text: str, passes: bool) -> None:
    assert verdict(parse_rule(text, config), outputs()) is passes


def test_failed_gate_message_names_value_and_limit(config: Config) -> None:
    [res] = check([parse_rule("imu.gyro_bias.sigma>1e-4", config)], "drive_7", outputs())
    assert not res.passed and res.log == "drive_7"
    assert "imu.gyro_bias[2].sigma" in res.message and "0.0003" in res.message
    assert res.value == pytest.approx(3e-4)


@pytest.mark.parametrize(("text", "k_speed", "passes"), [
    ("wheels.k_speed=0.5%", 0.0602, True),      # 0.33 % off
    ("wheels.k_speed=0.5%", 0.0604, False),     # 0.67 % off
    ("wheels.k_speed=0.5%", 0.0596, False),     # drift either way
    ("wheels.k_speed=0.0005", 0.0604, True),    # absolute, in the parameter's unit
    ("wheels.k_speed=0.0003", 0.0604, False),
    ("wheels.k_speed=3sigma", 0.0604, True),    # 0.0004 / hypot(2e-4, 1e-4) = 1.8 sigma
    ("wheels.k_speed=1sigma", 0.0604, False),
])
def test_max_drift_against_reference(config: Config, text: str, k_speed: float,
                                     passes: bool) -> None:
    rule = parse_drift(text, config, REFERENCE)
    assert verdict(rule, outputs(k_speed=k_speed)) is passes


def test_max_drift_vector_elements(config: Config) -> None:
    lever = (0.71, -0.41, 1.25)
    assert verdict(parse_drift("gnss.lever_arm[0]=0.02", config, REFERENCE), outputs(lever=lever))
    assert not verdict(parse_drift("gnss.lever_arm=0.02", config, REFERENCE),
                       outputs(lever=lever))  # z is 5 cm off
    [res] = check([parse_drift("gnss.lever_arm=0.02", config, REFERENCE)], "d",
                  outputs(lever=lever))
    assert "gnss.lever_arm[2]" in res.message


def test_missing_value_in_outputs_fails_the_gate(config: Config) -> None:
    out = outputs()
    del out["residuals"]["sensors"]["gnss"]
    [res] = check([parse_rule("gnss.whitened_rms>2", config)], "d", out)
    assert not res.passed and "residuals.json" in res.message


def test_non_finite_value_fails(config: Config) -> None:
    assert not verdict(parse_rule("gnss.whitened_rms>2", config),
                       outputs(gnss_wrms=float("nan")))


@pytest.mark.parametrize(("text", "needle"), [
    ("gnss.whitened_rms", "expected <sensor>.<field> <op> <number>"),
    ("gnss.whitened_rms>>2", "op"),
    ("gnss.whitened_rms>two", "'two' is not a number"),
    ("gps.whitened_rms>2", "no sensor 'gps'"),
    ("gnss.whitened_rsm>2", "did you mean 'whitened_rms'"),
    ("wheels.k_sped>2", "did you mean 'k_speed'"),
    ("imu.gyro_bias[3].sigma>1", "index [3] does not fit"),
    ("wheels.k_speed[0]>1", "index [0] does not fit"),
    ("wheels.wheelbase.sigma>0.1", "held fixed"),
    ("wheels.k_speed.sigmaa>0.1", "expected .value or .sigma"),
    ("gnss>2", "names no field"),
])
def test_malformed_rules_name_the_problem(config: Config, text: str, needle: str) -> None:
    with pytest.raises(GateError) as err:
        parse_rule(text, config)
    message = str(err.value)
    assert needle in message and text.strip() in message and "\n" not in message


@pytest.mark.parametrize(("text", "needle"), [
    ("wheels.k_speed", "expected <sensor>.<param>=<limit>"),
    ("wheels.k_speed=abc%", "not a number"),
    ("wheels.k_speed=-1%", "must not be negative"),
    ("wheels.k_steer=1%", "has no sensors.wheels.k_steer"),
    ("wheels.steer_offset=1%", "reference value of wheels.steer_offset is 0"),
    ("wheels.k_speed.sigma=1%", "drop '.sigma'"),
    ("gnss.whitened_rms=1", "no parameter 'whitened_rms'"),
])
def test_malformed_drift_rules(config: Config, text: str, needle: str) -> None:
    with pytest.raises(GateError) as err:
        parse_drift(text, config, REFERENCE, "ref.yaml")
    assert needle in str(err.value)


def test_reference_and_drift_go_together(config: Config, tmp_path: Path) -> None:
    with pytest.raises(GateError, match="needs --reference"):
        parse_gates([], ["wheels.k_speed=1%"], None, config)
    ref = tmp_path / "ref.yaml"
    ref.write_text(yaml.safe_dump(REFERENCE))
    with pytest.raises(GateError, match="at least one --max-drift"):
        parse_gates([], [], ref, config)
    with pytest.raises(GateError, match="no such reference"):
        parse_gates([], ["wheels.k_speed=1%"], tmp_path / "nope.yaml", config)
    (tmp_path / "bad.yaml").write_text("just: text\n")
    with pytest.raises(GateError, match="top-level 'sensors:'"):
        parse_gates([], ["wheels.k_speed=1%"], tmp_path / "bad.yaml", config)
    rules = parse_gates(["gnss.whitened_rms>2"], ["wheels.k_speed=1%"], ref, config)
    assert [r.name for r in rules] == ["gnss.whitened_rms>2", "drift wheels.k_speed=1%"]


def test_comma_separated_rules(config: Config) -> None:
    rules = parse_gates(["gnss.whitened_rms>2, mag.soft_iron[0,1]>0.05", "wheels.count<10"], [],
                        None, config)
    assert [r.name for r in rules] == ["gnss.whitened_rms>2", "mag.soft_iron[0][1]>0.05",
                                       "wheels.count<10"]
    assert [res.passed for res in check(rules, "d", outputs())] == [True, True, True]


def test_matrix_elements_by_flat_index(config: Config) -> None:
    assert parse_rule("mag.soft_iron[5]>1", config).target.index == (1, 2)
    with pytest.raises(GateError, match=r"index \[9\] does not fit mag.soft_iron: shape \[3, 3\]"):
        parse_rule("mag.soft_iron[9]>1", config)
    with pytest.raises(GateError, match="does not fit"):
        parse_rule("mag.soft_iron[0][3]>1", config)
