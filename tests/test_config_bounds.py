"""Hostile configs are refused quickly, in one line, without reading or expanding them whole."""

from __future__ import annotations

from pathlib import Path

import pytest
from cliutil import run_cli

from roamcal.config import load_calibration, load_config
from roamcal.config.validate import MAX_FILE_BYTES
from roamcal.errors import ConfigError

SAMPLE = Path(__file__).resolve().parents[1] / "sample_logs" / "drive_60s"


def alias_bomb(levels: int = 9) -> str:
    """Return the YAML 'billion laughs': each level lists the previous one nine times."""
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels + 1):
        refs = ", ".join([f"*a{i - 1}"] * 9)
        lines.append(f"a{i}: &a{i} [{refs}]")
    lines.append(f"sensors: {{imu: {{kind: imu, topic: /imu, params: {{gyro_bias: *a{levels}}}}}}}")
    return "\n".join(lines) + "\n"


def test_alias_bomb_is_refused_before_it_expands(tmp_path: Path) -> None:
    cfg = tmp_path / "bomb.yaml"
    cfg.write_text(alias_bomb())
    with pytest.raises(ConfigError, match=r"expands to more than \d+ YAML nodes") as err:
        load_config(cfg)  # unbounded, the did-you-mean/repr walk ran out of memory after ~90 s
    assert len(str(err.value)) < 300


def test_a_huge_value_is_quoted_short(tmp_path: Path) -> None:
    cfg = tmp_path / "big.yaml"
    cfg.write_text("sensors: {imu: {kind: imu, topic: /imu, params: {gyro_bias: [" +
                   ", ".join(["1.5"] * 20000) + "]}}}\n")
    with pytest.raises(ConfigError, match=r"sensors\.imu\.params\.gyro_bias") as err:
        load_config(cfg)
    assert len(str(err.value)) < 400 and "..." in str(err.value)


def test_recursive_alias_is_refused(tmp_path: Path) -> None:
    cfg = tmp_path / "loop.yaml"
    cfg.write_text("sensors: &s {imu: *s}\n")
    with pytest.raises(ConfigError, match="refers to itself"):
        load_config(cfg)


def test_oversized_and_endless_files_are_refused(tmp_path: Path) -> None:
    big = tmp_path / "big.yaml"
    big.write_bytes(b"#" * (MAX_FILE_BYTES + 10))
    with pytest.raises(ConfigError, match="larger than 4 MiB"):
        load_config(big)
    with pytest.raises(ConfigError, match="larger than 4 MiB"):
        load_calibration(big)
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config(Path("/dev/zero"))


def test_cli_refuses_dev_zero_in_one_line(tmp_path, monkeypatch, capsys) -> None:
    code, _, err = run_cli(monkeypatch, capsys, "calibrate", SAMPLE / "drive.mcap",
                           "--config", "/dev/zero", "--out", tmp_path / "out")
    assert code == 2
    assert [ln for ln in err.splitlines() if ln.strip()] == [
        "roamcal: error: /dev/zero: not a regular file; pass the config's YAML file"]
    assert not (tmp_path / "out").exists()
