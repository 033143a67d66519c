"""Hostile and careless calibration files: deep nesting, devices, FIFOs, huge files, empty or partial files,
path keys that climb out with '..', control characters. Each is one clear ConfigError naming the file (and the
key), and `mavrl config check` exits 1 with one line and no traceback."""

import os
import re
import subprocess
import sys
import threading

import pytest
from conftest import REPO_ROOT

from mavrl_deploy.config import (
    CALIBRATION_DIR,
    MAX_CONFIG_BYTES,
    ConfigError,
    load_config,
    load_drone_config,
)

SIM_TOML = (CALIBRATION_DIR / "sim.toml").read_text()


def _check_cli(path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "config", "check", str(path)], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=60)


def _refused_in_one_line(path, *needles) -> str:
    res = _check_cli(path)
    assert res.returncode == 1, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr and res.stdout == "", (res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    for needle in (str(path), *needles):
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def test_deep_nesting_is_a_config_error(tmp_path):
    p = tmp_path / "deep.toml"
    p.write_text("x = " + "[" * 2000 + "]" * 2000 + "\n")
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_config(p)
    _refused_in_one_line(p, "nested too deeply")


@pytest.mark.parametrize("path, kind", [("/dev/zero", "a device"), ("/dev/null", "a device")])
def test_device_is_refused_without_reading_it(path, kind):
    with pytest.raises(ConfigError, match=kind):
        load_config(path)
    _refused_in_one_line(path, kind)


def test_fifo_is_refused_without_waiting_for_a_writer(tmp_path):
    fifo = tmp_path / "drone.toml"
    os.mkfifo(fifo)
    got: list = []
    t = threading.Thread(target=lambda: got.append(_check_cli(fifo)), daemon=True)
    t.start()
    t.join(30)
    if t.is_alive():      # unblock the reader so the thread ends, then fail
        with open(fifo, "w"):
            pass
        t.join(10)
        pytest.fail("config check waited on a FIFO")
    assert got[0].returncode == 1 and "a FIFO" in got[0].stderr and "Traceback" not in got[0].stderr


def test_folder_and_huge_file_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="is a folder"):
        load_config(tmp_path)
    big = tmp_path / "big.toml"
    big.write_bytes(b"# " + b"x" * MAX_CONFIG_BYTES + b"\n")
    _refused_in_one_line(big, f"larger than {MAX_CONFIG_BYTES} bytes")


@pytest.mark.parametrize("text, missing", [
    ("", "[airframe], [camera], [mavlink] tables"),
    ("# nothing but a comment\n", "[airframe], [camera], [mavlink] tables"),
    (SIM_TOML.split("[camera]")[0], "[camera], [mavlink] tables"),
    (re.sub(r"\[camera\].*?(?=\n\[)", "", SIM_TOML, flags=re.S), "[camera] table"),
])
def test_empty_or_partial_drone_file_is_refused(tmp_path, text, missing):
    p = tmp_path / "partial.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match="missing the " + missing.replace("[", r"\[").replace("]", r"\]")):
        load_drone_config(p)
    _refused_in_one_line(p, "missing the " + missing)


def test_shipped_files_have_every_required_table():
    for path in sorted(CALIBRATION_DIR.glob("*.toml")):
        assert load_drone_config(path).name, path


@pytest.mark.parametrize("key, value", [
    ("policy.model_dir", "../../etc"),
    ("policy.model_dir", "models/../../../etc"),
    ("logging.directory", "../../var/tmp"),
    ("mavlink.signing_key_file", "../secrets/key"),
])
def test_path_keys_may_not_climb_out(tmp_path, key, value):
    table, name = key.split(".")
    p = tmp_path / "escape.toml"
    body = SIM_TOML if f"[{table}]" not in SIM_TOML else SIM_TOML.replace(f"[{table}]", f"[{table}]\n{name} = \"{value}\"")
    if f"[{table}]" not in SIM_TOML:
        body += f"\n[{table}]\n{name} = \"{value}\"\n"
    p.write_text(body)
    _refused_in_one_line(p, key, repr(value), "'..'")


def test_absolute_and_inside_paths_are_fine(tmp_path):
    p = tmp_path / "ok.toml"
    p.write_text(SIM_TOML + '\n[policy]\nmodel_dir = "models/default"\n[logging]\ndirectory = "/var/log/mavrl"\n')
    cfg = load_drone_config(p)
    assert cfg.policy.model_dir == "models/default" and cfg.logging.directory == "/var/log/mavrl"


@pytest.mark.parametrize("name", ["a\\u001b[31mred", "bell\\u0007", "line\\nbreak", "rtl\\u202eevil", "del\\u007f"])
def test_control_characters_are_refused_not_printed(tmp_path, name):
    p = tmp_path / "ctrl.toml"
    p.write_text(SIM_TOML.replace('name = "sim-5inch"', f'name = "{name}"'))
    line = _refused_in_one_line(p, "name = ", "control character")
    assert not any(ord(c) < 32 or 0x7f <= ord(c) < 0xa0 or c == "\u202e" for c in line), repr(line)
