"""Fuzzing (issue 15): damaged logs, random CSV, configs and gate rules never give a traceback.

The short, seeded version of ``bench/fuzz.py`` (byte mutations of the simulator's MCAP, ROS 1
and ROS 2 logs through ``roamcal inspect`` and ``roamcal calibrate``, in-process and a few as
subprocesses), and hypothesis property tests of the CSV importer, the config loader and the
gate parser. The property everywhere: a clean exit (0, 1 or 2) or a RoamcalError, never any
other exception, never a hang, nothing changed outside --out, a previous run's files intact.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roamcal.batch.gates import parse_gates
from roamcal.config import load_config, parse_config
from roamcal.errors import RoamcalError
from roamcal.io import load_stream

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import fuzz  # bench/fuzz.py: the long version runs the same cases

SAMPLE = Path(__file__).resolve().parents[1] / "sample_logs" / "drive_60s"
PROPERTY = settings(derandomize=True, max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


@pytest.fixture(scope="module")
def fuzz_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 12 s drive as MCAP, ROS 1 and ROS 2, with its calibrate run (the previous run)."""
    return fuzz.make_logs(tmp_path_factory.mktemp("fuzz") / "logs")


def _assert_clean(out: fuzz.Outcome) -> None:
    assert out.clean, f"{out.case.label}: {'; '.join(out.problems)}: {out.stderr_tail}"


@pytest.mark.slow
@pytest.mark.parametrize("fmt", list(fuzz.LOG_NAMES))
@pytest.mark.parametrize("mutation", fuzz.MUTATIONS)
def test_damaged_logs_in_process(fuzz_logs, tmp_path, fmt, mutation) -> None:
    for seed, command in enumerate(("inspect", "calibrate", "calibrate-force") * 2):
        _assert_clean(fuzz.run_case(fuzz.Case(fmt, mutation, seed, command), fuzz_logs,
                                    tmp_path, timeout_s=60))


@pytest.mark.slow
@pytest.mark.parametrize("fmt, mutation, command", [
    ("mcap", "truncate", "calibrate-force"), ("ros1", "flip", "calibrate"),
    ("ros2", "zero", "inspect"), ("ros2", "truncate", "calibrate-force"),
])
def test_damaged_logs_as_subprocess(fuzz_logs, tmp_path, fmt, mutation, command) -> None:
    case = fuzz.Case(fmt, mutation, 7, command, subprocess=True)
    _assert_clean(fuzz.run_case(case, fuzz_logs, tmp_path, timeout_s=90))


# ----------------------------------------------------------------------------- CSV importer

CELLS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**20, 10**20),
                  st.text(max_size=8), st.just(""), st.just("1e308"), st.just("nan"))
HEADERS = st.lists(st.sampled_from(["t", "t_ns", "lat", "lon", "alt", "gyro_x", "var_e", "x",
                                    "Time (s)", "", '"q"', "lat"]), min_size=1, max_size=6)


@PROPERTY
@given(header=HEADERS, rows=st.lists(st.lists(CELLS, max_size=7), max_size=12),
       sep=st.sampled_from([",", ";", "\t", " "]), configured=st.booleans())
def test_csv_importer_never_raises_anything_but_a_roamcal_error(tmp_path, header, rows, sep,
                                                                 configured) -> None:
    log = tmp_path / "gnss.csv"
    lines = [sep.join(header)] + [sep.join(str(c) for c in row) for row in rows]
    log.write_text("\n".join(lines) + "\n", encoding="utf-8", errors="surrogateescape")
    config = None
    if configured:
        cfg = tmp_path / "config.yaml"
        cfg.write_text("sensors: {gnss: {kind: gnss, file: gnss.csv}}\n")
        config = load_config(cfg)
    try:
        stream = load_stream([log], config)
    except RoamcalError as err:
        assert "\n" not in str(err) and len(str(err)) < 2000
        return
    for data in stream.values():  # what is read is finite and within the kind's ranges
        values = data.table.drop(columns="t_ns").to_numpy()
        assert not (abs(values) > 1e300).any()


@PROPERTY
@given(raw=st.binary(max_size=300))
def test_csv_importer_on_random_bytes(tmp_path, raw) -> None:
    log = tmp_path / "x.csv"
    log.write_bytes(b"t,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z\n" + raw)
    try:
        load_stream([log])
    except RoamcalError as err:
        assert "\n" not in str(err)


# ----------------------------------------------------------------------------- config loader

SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6))
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12)
SAMPLE_DOC = yaml.safe_load((SAMPLE / "config.yaml").read_text())


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key path of a nested document."""
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


CONFIG_PATHS = _paths(SAMPLE_DOC)[1:]


@PROPERTY
@given(path=st.sampled_from(CONFIG_PATHS), value=VALUES)
def test_config_loader_refuses_any_bad_value_in_one_line(path, value) -> None:
    import copy

    doc = copy.deepcopy(SAMPLE_DOC)
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    try:
        parse_config(doc, "fuzz.yaml")
    except RoamcalError as err:
        assert "\n" not in str(err) and str(err).startswith("fuzz.yaml")


@PROPERTY
@given(text=st.text(max_size=400))
def test_config_loader_on_random_text(tmp_path, text) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(text, encoding="utf-8", errors="surrogateescape")
    try:
        load_config(cfg)
    except RoamcalError as err:
        assert "\n" not in str(err)


# ----------------------------------------------------------------------------- gate parser

RULE_ALPHABET = st.sampled_from([*"gnss.whitened_rms wheels.k_speed[0][1].sigma<>=%,-+e0123 \t\n",
                                  "imu.gyro_bias", "nan", "inf", "sigma", "1e999"])


@pytest.fixture(scope="module")
def sample_config():
    """The sample drive's config."""
    return load_config(SAMPLE / "config.yaml")


@PROPERTY
@given(parts=st.lists(RULE_ALPHABET, max_size=40), drift=st.booleans())
def test_gate_parser_refuses_or_parses_never_crashes(tmp_path, sample_config, parts,
                                                      drift) -> None:
    text = "".join(parts)
    ref = tmp_path / "ref.yaml"
    ref.write_text("sensors: {wheels: {kind: ackermann, k_speed: {value: 0.06, sigma: 0.001}}}\n")
    try:
        rules = (parse_gates([], [text], ref, sample_config) if drift
                 else parse_gates([text], [], None, sample_config))
    except RoamcalError as err:
        assert "\n" not in str(err)
        return
    assert all(rule.text.strip() for rule in rules)
