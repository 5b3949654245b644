"""``roamcal diff A.yaml B.yaml``: parameter by parameter, the change and the change in sigmas."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from cliutil import run_cli
from simrun import SimRun, simulated_run

from roamcal.report.diff import FLAG_SIGMAS, compare, compare_files, diff_doc


def _cal(k_speed: float, k_sigma: float | None, bias: list[float], extra: bool = False
         ) -> dict:
    sensors = {
        "wheels": {"kind": "ackermann",
                   "k_speed": {"value": k_speed, "sigma": k_sigma, "unit": "m/s per raw unit",
                               "estimated": k_sigma is not None,
                               "fixed": k_sigma is None},
                   "wheelbase": {"value": 1.25, "sigma": None, "unit": "m", "estimated": False,
                                 "fixed": True}},
        "imu": {"kind": "imu",
                "gyro_bias": {"value": bias, "sigma": [1e-4, 1e-4, 2e-4], "unit": "rad/s",
                              "estimated": True, "fixed": False}},
    }
    if extra:
        sensors["gnss"] = {"kind": "gnss", "lever_arm": {"value": [0.5, 0.0, 1.2],
                                                         "sigma": [0.01] * 3, "unit": "m"}}
    return {"roamcal_version": "0", "sensors": sensors}


def _write(path: Path, doc: dict) -> Path:
    path.write_text(yaml.safe_dump(doc))
    return path


def _by_key(diffs):
    return {d.key: d for d in diffs}


def test_change_is_measured_in_combined_sigmas() -> None:
    a = _cal(0.0580, 1e-5, [1e-3, 0.0, 0.0])
    b = _cal(0.0580 + 5e-5, 1e-5, [1e-3 + 1e-4, 0.0, -2e-4], extra=True)
    d = _by_key(compare(a, b))
    k = d["wheels.k_speed"]
    assert k.delta[0] == pytest.approx(5e-5)
    assert k.max_sigmas == pytest.approx(5e-5 / np.hypot(1e-5, 1e-5))
    assert k.flagged
    g = d["imu.gyro_bias"]
    assert np.allclose(g.sigmas, [1e-4 / np.hypot(1e-4, 1e-4), 0.0, -2e-4 / np.hypot(2e-4, 2e-4)])
    assert not g.flagged and g.max_sigmas < FLAG_SIGMAS
    assert d["wheels.wheelbase"].status == "fixed in both" and d["wheels.wheelbase"].sigmas is None
    assert d["gnss.lever_arm"].status == "only in B"


def test_a_calibration_against_itself_differs_by_nothing(tmp_path: Path) -> None:
    a = _write(tmp_path / "a.yaml", _cal(0.058, 1e-5, [1e-3, 2e-3, 3e-3]))
    doc = diff_doc(compare_files(a, a), a, a)
    assert doc["max_sigmas"] == 0.0 and doc["flagged"] == []


def test_shape_mismatch_is_reported_not_crashed() -> None:
    a = _cal(0.058, 1e-5, [1e-3, 2e-3, 3e-3])
    b = _cal(0.058, 1e-5, [1e-3, 2e-3])
    b["sensors"]["imu"]["gyro_bias"]["sigma"] = [1e-4, 1e-4]
    d = _by_key(compare(a, b))
    assert d["imu.gyro_bias"].status == "shape differs" and d["imu.gyro_bias"].sigmas is None


def _run(args: list[str], monkeypatch, capsys) -> tuple[int, str, str]:
    return run_cli(monkeypatch, capsys, *args, columns=160)


def test_cli_table_json_and_fail_above(tmp_path: Path, monkeypatch, capsys) -> None:
    a = _write(tmp_path / "a.yaml", _cal(0.0580, 1e-5, [1e-3, 0.0, 0.0]))
    b = _write(tmp_path / "b.yaml", _cal(0.0581, 1e-5, [1e-3, 0.0, 0.0]))
    code, out, _ = _run(["diff", str(a), str(b)], monkeypatch, capsys)
    assert code == 0
    assert "wheels.k_speed" in out and "differs" in out and "+7.07" in out
    code, out, _ = _run(["diff", str(a), str(b), "--json"], monkeypatch, capsys)
    doc = json.loads(out)
    assert code == 0 and doc["flagged"] == ["wheels.k_speed"]
    entry = next(p for p in doc["params"] if p["key"] == "wheels.k_speed")
    assert entry["sigmas"][0] == pytest.approx(1e-4 / np.hypot(1e-5, 1e-5))
    code, _, err = _run(["diff", str(a), str(b), "--fail-above", "5"], monkeypatch, capsys)
    assert code == 1 and "wheels.k_speed" in err
    code, _, _ = _run(["diff", str(a), str(b), "--fail-above", "10"], monkeypatch, capsys)
    assert code == 0


def test_cli_bad_file_is_one_line_exit_2(tmp_path: Path, monkeypatch, capsys) -> None:
    a = _write(tmp_path / "a.yaml", _cal(0.058, 1e-5, [0.0, 0.0, 0.0]))
    bad = tmp_path / "bad.yaml"
    bad.write_text("just: text\n")
    code, _, err = _run(["diff", str(a), str(bad)], monkeypatch, capsys)
    assert code == 2 and "bad.yaml" in err and "Traceback" not in err
    code, _, err = _run(["diff", str(a), str(tmp_path / "missing.yaml")], monkeypatch, capsys)
    assert code == 2 and "missing.yaml" in err


@pytest.mark.slow
def test_two_simulated_runs_agree_within_their_sigmas(sim_run: SimRun, tmp_path: Path) -> None:
    """Same vehicle, two seeds: the calibrations differ by a few sigmas at most."""
    other = simulated_run(tmp_path / "b", seed=1)
    diffs = _by_key(compare_files(sim_run.out / "calibration.yaml",
                                  other.out / "calibration.yaml"))
    assert diffs["wheels.k_speed"].status == "compared"
    assert diffs["wheels.k_speed"].max_sigmas < 6.0
