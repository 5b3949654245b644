"""roamcal batch: parallel runs over simulated logs, a corrupt log, gates, JUnit, a Dask cluster."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import distributed  # the [test] extra installs these: a missing one fails, never skips
import fsspec
import numpy as np
import pytest
import yaml
from cliutil import run_cli
from lxml import etree as lxml_etree

from roamcal import batch as bt
from roamcal.config import Config, load_config
from roamcal.io import load_stream

SEEDS = (1, 2, 3)
XSD = Path(__file__).parent / "data" / "junit.xsd"


@pytest.fixture(scope="module")
def fleet(drives_20s: dict[int, Path], tmp_path_factory: pytest.TempPathFactory
          ) -> dict[str, Any]:
    """The three simulated 20 s drives (all named drive.mcap) and a corrupt log."""
    logs = [drives_20s[seed] for seed in SEEDS]
    corrupt = tmp_path_factory.mktemp("fleet") / "corrupt.mcap"
    corrupt.write_bytes(logs[0].read_bytes()[:64] + bytes(range(256)) * 8)  # magic, then garbage
    return {"logs": logs, "corrupt": corrupt, "config": logs[0].parent / "config.yaml",
            "truth": logs[0].parent / "truth.yaml"}


def entries(out_dir: Path) -> dict[str, dict[str, Any]]:
    """Return summary.json's log entries by folder name."""
    doc = json.loads((out_dir / "summary.json").read_text())
    return {e["stem"]: e for e in doc["logs"]}


def assert_residuals_match(entry: dict[str, Any], folder: Path) -> None:
    """Check that a summary entry repeats the statistics of the log's own residuals.json."""
    sensors = json.loads((folder / "residuals.json").read_text())["sensors"]
    assert set(entry["residuals"]) == set(sensors)
    for sensor, stats in entry["residuals"].items():
        assert stats == pytest.approx({k: sensors[sensor][k] for k in stats}, rel=1e-12)


@pytest.mark.slow
def test_parallel_run_with_a_corrupt_log(fleet: dict[str, Any], tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    junit = tmp_path / "junit.xml"
    code, stdout, err = run_cli(monkeypatch, capsys, "batch", *fleet["logs"], fleet["corrupt"],
                                "--config", fleet["config"], "--out", out, "--jobs", 2,
                                "--fail-on", "gnss.whitened_rms>5", "--junit", junit)
    assert code == 2, err
    assert "Traceback" not in err
    assert "summary.json" in stdout
    # the corrupt log is named on stderr in one line; the verdict is the last line
    fail_lines = [line for line in err.splitlines() if "corrupt" in line and "FAIL" in line]
    assert len(fail_lines) == 1 and "corrupt.mcap" in fail_lines[0]
    assert err.strip().splitlines()[-1].startswith("roamcal: error: 3 of 4 log(s) ran")

    doc = json.loads((out / "summary.json").read_text())
    assert doc["exit_code"] == 2
    assert doc["counts"] == {"logs": 4, "ok": 3, "gate_failed": 0, "failed": 1, "timed_out": 0,
                             "pending": 0}
    assert doc["complete"] is True
    by = entries(out)
    assert set(by) == {"car1_drive", "car2_drive", "car3_drive", "corrupt"}  # same-named logs
    bad = by["corrupt"]
    assert bad["status"] == "failed" and bad["exit_code"] == 2
    assert "corrupt.mcap" in bad["error"] and bad["error_type"] == "LogReadError"
    truth = yaml.safe_load(fleet["truth"].read_text())["sensors"]
    config = load_config(fleet["config"])
    for seed, log in zip(SEEDS, fleet["logs"], strict=True):
        e = by[f"car{seed}_drive"]
        folder = out / f"car{seed}_drive"
        assert e["status"] == "ok" and e["duration_s"] > 0
        assert e["messages"] == load_stream([log], config).n_messages  # every measurement read
        cal = yaml.safe_load((folder / "calibration.yaml").read_text())["sensors"]
        assert_residuals_match(e, folder)
        # the summary repeats the log's own calibration.yaml, and that is near the truth
        k = e["params"]["wheels.k_speed"]
        assert k["value"] == pytest.approx(cal["wheels"]["k_speed"]["value"], rel=1e-12)
        assert k["sigma"] == pytest.approx(cal["wheels"]["k_speed"]["sigma"], rel=1e-12)
        true_k = truth["wheels"]["k_speed"]["value"]
        assert abs(k["value"] - true_k) < max(5 * k["sigma"], 0.005 * true_k)
        assert 0.3 < e["residuals"]["gnss"]["whitened_rms"] < 3
        assert e["gates"][0]["passed"]

    rows = (out / "summary.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert header[:5] == ["log", "stem", "status", "exit_code", "duration_s"]
    for col in ("wheels.k_speed", "wheels.k_speed.sigma", "imu.gyro_bias[2].sigma",
                "gnss.whitened_rms"):
        assert col in header  # columns are spelled as gates
    assert len(rows) == 5
    # JUnit: 4 logs x (run + 1 gate); the corrupt log's run errs and its gate is skipped
    suites = ET.parse(junit).getroot()
    assert (suites.get("tests"), suites.get("failures"), suites.get("errors"),
            suites.get("skipped")) == ("8", "0", "1", "1")


@pytest.mark.slow
def test_gates_pass_and_fail(fleet: dict[str, Any], tmp_path: Path,
                             monkeypatch: pytest.MonkeyPatch,
                             capsys: pytest.CaptureFixture[str]) -> None:
    logs = fleet["logs"][:2]
    common = ("--config", fleet["config"], "--jobs", 2, "--reference", fleet["truth"])
    code, _, err = run_cli(monkeypatch, capsys, "batch", *logs, "--out", tmp_path / "a", *common,
                           "--fail-on", "gnss.whitened_rms>3", "--fail-on",
                           "wheels.k_speed.sigma>0.001", "--max-drift", "wheels.k_speed=1%")
    assert code == 0, err
    doc = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert doc["gates"] == ["gnss.whitened_rms>3", "wheels.k_speed.sigma>0.001",
                            "drift wheels.k_speed=1%"]
    assert all(g["passed"] for e in doc["logs"] for g in e["gates"])

    code, _, err = run_cli(monkeypatch, capsys, "batch", *logs, "--out", tmp_path / "b", *common,
                           "--fail-on", "wheels.k_speed.sigma>1e-9", "--max-drift",
                           "wheels.k_speed=1e-7")
    assert code == 1, err
    assert "roamcal: quality gate failed:" in err
    assert "wheels.k_speed.sigma =" in err and "drift" in err
    by = entries(tmp_path / "b")
    assert all(e["status"] == "gate_failed" and e["exit_code"] == 1 for e in by.values())
    assert all(not g["passed"] for e in by.values() for g in e["gates"])


@pytest.mark.parametrize(("args", "needle"), [
    (("--fail-on", "gnss.whitened_rsm>2"), "did you mean 'whitened_rms'"),
    (("--fail-on", "gnss.whitened_rms=>2"), "expected <sensor>.<field> <op> <number>"),
    (("--max-drift", "wheels.k_speed=1%"), "needs --reference"),
    (("--jobs", "0"), "--jobs"),
    (("--scheduler", "tcp://nowhere"), "expected tcp://HOST:PORT"),
])
def test_bad_options_exit_2_before_any_run(fleet: dict[str, Any], tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str],
                                           args: tuple[str, ...], needle: str) -> None:
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "batch", fleet["logs"][0], "--config",
                           fleet["config"], "--out", out, *args)
    assert code == 2
    assert needle in err and "Traceback" not in err
    assert not (out / "summary.json").exists()


@pytest.mark.slow
def test_rerun_needs_force_and_clears_a_failed_logs_old_outputs(
        fleet: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "drive.mcap"
    log.write_bytes(fleet["logs"][0].read_bytes())
    out = tmp_path / "out"
    args = ("batch", log, "--config", fleet["config"], "--out", out, "--calibration",
            fleet["truth"])
    code, _, err = run_cli(monkeypatch, capsys, *args)
    assert code == 0, err
    used = yaml.safe_load((out / "drive" / "config.used.yaml").read_text())
    truth = yaml.safe_load(fleet["truth"].read_text())["sensors"]
    assert used["sensors"]["wheels"]["params"]["k_speed"] == \
        pytest.approx(truth["wheels"]["k_speed"]["value"])  # --calibration: initial values
    code, _, err = run_cli(monkeypatch, capsys, *args)
    assert code == 2 and "already holds an earlier batch" in err and "--force" in err
    log.write_bytes(b"not a log any more")
    code, _, err = run_cli(monkeypatch, capsys, *args, "--force")
    assert code == 2, err
    assert entries(out)["drive"]["status"] == "failed"
    assert not (out / "drive" / "calibration.yaml").exists()  # no stale result beside a failure


@pytest.mark.slow
def test_track_mode_runs_track_with_the_given_calibration(
        fleet: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    common = ("--config", fleet["config"], "--calibration", fleet["truth"], "--track")
    code, _, err = run_cli(monkeypatch, capsys, "batch", *fleet["logs"][:2], fleet["corrupt"],
                           *common, "--out", out, "--fail-on", "gnss.whitened_rms>3",
                           "--junit", tmp_path / "j.xml")
    assert code == 2, err
    doc = json.loads((out / "summary.json").read_text())
    assert doc["mode"] == "track" and doc["counts"]["ok"] == 2 and doc["counts"]["failed"] == 1
    for stem in ("car1_drive", "car2_drive"):
        e = entries(out)[stem]
        track = json.loads((out / stem / "track.json").read_text())
        assert track["mode"] == "batch" and track["keyframes"] > 0 and track["gnss_gaps"] == []
        assert not (out / stem / "calibration.yaml").exists()  # nothing estimated
        assert_residuals_match(e, out / stem)
        assert 0.3 < e["residuals"]["gnss"]["whitened_rms"] < 3 and e["gates"][0]["passed"]
    cases = ET.parse(tmp_path / "j.xml").getroot().iter("testcase")
    assert {c.get("name") for c in cases} == {"track", "gate gnss.whitened_rms>3"}
    code, _, err = run_cli(monkeypatch, capsys, "batch", fleet["logs"][0], *common, "--out",
                           tmp_path / "o2", "--fail-on", "wheels.k_speed>1")
    assert code == 2 and "estimates no parameters" in err


@pytest.mark.slow
def test_unreachable_scheduler_is_one_line(fleet: dict[str, Any], tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(bt.executors, "SCHEDULER_TIMEOUT_S", 1.0)
    code, _, err = run_cli(monkeypatch, capsys, "batch", fleet["logs"][0], "--config",
                           fleet["config"], "--out", tmp_path / "out", "--scheduler",
                           "tcp://127.0.0.1:9")
    assert code == 2 and "Traceback" not in err
    [line] = [x for x in err.splitlines() if x.strip()]
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in line


@pytest.mark.slow
def test_junit_validates_and_counts(fleet: dict[str, Any], tmp_path: Path) -> None:
    config = load_config(fleet["config"])
    from roamcal.batch.gates import parse_gates

    gates = parse_gates(["gnss.whitened_rms>3", "wheels.k_speed.sigma>1e-9"], [], None, config)
    opts = bt.BatchOptions(logs=(str(fleet["logs"][0]), str(fleet["corrupt"])), config=config,
                           out_dir=tmp_path / "out", jobs=2, gates=tuple(gates),
                           junit=tmp_path / "report.xml")
    outcome = bt.run_batch(opts)
    assert outcome.exit_code == 2
    schema = lxml_etree.XMLSchema(lxml_etree.parse(str(XSD)))
    doc = lxml_etree.parse(str(tmp_path / "report.xml"))
    assert schema.validate(doc), schema.error_log

    root = ET.parse(tmp_path / "report.xml").getroot()
    assert root.tag == "testsuites"
    assert (root.get("tests"), root.get("failures"), root.get("errors"), root.get("skipped")) \
        == ("6", "1", "1", "2")  # 2 logs x (run + 2 gates); 1 gate failed, 1 run errored
    suites = {s.get("name"): s for s in root.findall("testsuite")}
    good, bad = suites["roamcal.batch.drive"], suites["roamcal.batch.corrupt"]
    cases = {c.get("name"): c for c in good.findall("testcase")}
    assert set(cases) == {"calibrate", "gate gnss.whitened_rms>3",
                          "gate wheels.k_speed.sigma>1e-09"}
    assert cases["calibrate"].find("error") is None
    assert cases["gate gnss.whitened_rms>3"].find("failure") is None
    failure = cases["gate wheels.k_speed.sigma>1e-09"].find("failure")
    assert failure is not None and "wheels.k_speed.sigma =" in failure.get("message")
    bad_cases = bad.findall("testcase")
    error = bad_cases[0].find("error")
    assert error is not None and "corrupt.mcap" in error.get("message")
    assert all(c.find("skipped") is not None for c in bad_cases[1:])
    assert float(good.get("time")) > 0


def crash_on_marked_log(log: Path, config: Config, out: Path) -> int | None:
    """Run the real pipeline, but kill the worker process on a log whose name says so."""
    if "crash" in log.name:
        os._exit(3)
    return bt.calibrate_runner(log, config, out)


@pytest.mark.slow
def test_dying_worker_fails_only_its_own_log(fleet: dict[str, Any], tmp_path: Path) -> None:
    crash = tmp_path / "crash.mcap"
    crash.write_bytes(fleet["logs"][0].read_bytes())
    logs = (str(fleet["logs"][1]), str(crash), str(fleet["logs"][2]))
    opts = bt.BatchOptions(logs=logs, config=load_config(fleet["config"]),
                           out_dir=tmp_path / "out", jobs=2, runner=crash_on_marked_log)
    outcome = bt.run_batch(opts)
    status = {r.result.stem: r.result for r in outcome.records}
    assert not status["crash"].ok and "worker process died" in status["crash"].error
    assert status["car2_drive"].ok and status["car3_drive"].ok
    assert outcome.exit_code == 2


@pytest.mark.slow
def test_url_logs_are_fetched_by_the_worker(fleet: dict[str, Any], tmp_path: Path) -> None:
    mem = fsspec.filesystem("memory")
    mem.pipe("/fleet/car1.mcap", fleet["logs"][0].read_bytes())
    config = load_config(fleet["config"])
    job = bt.LogJob("memory://fleet/car1.mcap", "memory://fleet/car1.mcap", "car1",
                    str(tmp_path / "car1"), config, ship=True)
    result = bt.run_log(job)  # in this process: the memory file system is per process
    assert result.ok, result.error
    assert "calibration.yaml" in (result.files or {})
    missing = bt.run_log(bt.LogJob("memory://fleet/nope.mcap", "memory://fleet/nope.mcap",
                                   "nope", str(tmp_path / "nope"), config, ship=True))
    assert not missing.ok and "nope.mcap" in missing.error and "cannot fetch" in missing.error


def test_unique_folder_names() -> None:
    assert bt.unique_stems(["a/drive.mcap", "b/drive.mcap", "c/other.bag", "d/bag_ros2"]) == \
        ["a_drive", "b_drive", "other", "bag_ros2"]
    assert bt.unique_stems(["v/drive.mcap", "v/drive.bag", "v/drive_ros2"]) == \
        ["v_drive_mcap", "v_drive_bag", "drive_ros2"]
    assert bt.unique_stems(["x/drive.mcap", "x/drive.mcap"]) == ["x_drive_mcap", "x_drive_mcap-2"]
    assert bt.unique_stems(["s3://bucket/v1/drive.mcap", "s3://bucket/v2/drive.mcap"]) == \
        ["v1_drive", "v2_drive"]


@pytest.mark.slow
def test_local_cluster_equals_process_pool(fleet: dict[str, Any], tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    logs = (*fleet["logs"][:2], fleet["corrupt"])
    common = ("--config", fleet["config"], "--fail-on", "gnss.whitened_rms>3")
    code_local, _, err = run_cli(monkeypatch, capsys, "batch", *logs, *common, "--jobs", 2,
                                 "--out", tmp_path / "local")
    assert code_local == 2, err
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        code_dask, _, err = run_cli(monkeypatch, capsys, "batch", *logs, *common, "--scheduler",
                                    cluster.scheduler_address, "--out", tmp_path / "dask")
    assert code_dask == code_local, err
    local, dask = entries(tmp_path / "local"), entries(tmp_path / "dask")
    assert set(local) == set(dask)
    for stem, a in local.items():
        b = dask[stem]
        assert (a["status"], a["error"], a["messages"]) == (b["status"], b["error"], b["messages"])
        assert a["params"].keys() == b["params"].keys()
        for key, p in a["params"].items():
            for what in ("value", "sigma"):
                np.testing.assert_allclose(p[what], b["params"][key][what], rtol=1e-9,
                                           atol=1e-15, err_msg=f"{stem} {key}.{what}")
        assert a["residuals"].keys() == b["residuals"].keys()
        assert bool(a["residuals"]) == (a["status"] != "failed")
        for sensor, stats in a["residuals"].items():
            assert stats == pytest.approx(b["residuals"][sensor], rel=1e-9)
        assert [g["passed"] for g in a["gates"]] == [g["passed"] for g in b["gates"]]
    # the Dask workers shipped the per-log files back into DIR
    for stem in ("car1_drive", "car2_drive"):
        shipped = yaml.safe_load((tmp_path / "dask" / stem / "calibration.yaml").read_text())
        assert shipped["sensors"]["wheels"]["k_speed"]["value"] == \
            pytest.approx(dask[stem]["params"]["wheels.k_speed"]["value"], rel=1e-12)
        assert_residuals_match(dask[stem], tmp_path / "dask" / stem)
    assert json.loads((tmp_path / "dask" / "summary.json").read_text())["scheduler"] == \
        cluster.scheduler_address


def test_folders_and_url_patterns_expand_to_logs(tmp_path: Path) -> None:
    for rel in ("v1/a.mcap", "v1/b.bag", "v2/day1/c.mcap", "v2/notes.txt"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"x")
    ros2 = tmp_path / "v2" / "bag_ros2"
    ros2.mkdir()
    (ros2 / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (ros2 / "bag_ros2_0.mcap").write_bytes(b"x")  # storage inside a ROS 2 bag: not a log
    found = bt.expand_logs([str(tmp_path)])
    assert [Path(x).relative_to(tmp_path).as_posix() for x in found] == \
        ["v1/a.mcap", "v1/b.bag", "v2/bag_ros2", "v2/day1/c.mcap"]
    assert bt.expand_logs([str(ros2), "missing.mcap"]) == [str(ros2), "missing.mcap"]
    mem = fsspec.filesystem("memory")
    for car in ("car1", "car2"):
        mem.pipe(f"/fleet/{car}/drive.mcap", b"x")
    assert bt.expand_logs(["memory://fleet/*/drive.mcap"]) == \
        ["memory://fleet/car1/drive.mcap", "memory://fleet/car2/drive.mcap"]
    with pytest.raises(bt.BatchError, match="matches no log"):
        bt.expand_logs(["memory://fleet/*/nothing.bag"])


def _modules_after(code: str) -> set[str]:
    """Return the modules a fresh interpreter holds after running ``code``."""
    out = subprocess.run([sys.executable, "-c", f"import sys; {code}; print(*sys.modules)"],
                         check=True, capture_output=True, text=True).stdout
    return set(out.split())


@pytest.mark.slow
def test_batch_sits_on_top_and_draws_nothing() -> None:
    """No per-run module imports roamcal.batch; batch needs no terminal library (the CLI draws)."""
    below = _modules_after("import roamcal.pipeline, roamcal.track, roamcal.report, "
                           "roamcal.inspect")
    assert not {m for m in below if m.startswith("roamcal.batch")}
    assert not {m for m in _modules_after("import roamcal.batch") if m.split(".")[0] == "rich"}
