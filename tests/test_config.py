"""config.py: every shipped file loads; bad keys and values give one clear line (library and CLI)."""

import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavrl_deploy.config import CALIBRATION_DIR, ConfigError, DroneConfig, load_config

SHIPPED = sorted(CALIBRATION_DIR.glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_calibration_files_load(path):
    cfg = load_config(path)
    assert isinstance(cfg, DroneConfig)
    assert 0 < cfg.airframe.hover_thrust < 1


def test_shipped_set_is_complete():
    assert {p.name for p in SHIPPED} >= {"sim.toml", "example-5inch.toml"}


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


def test_out_of_range_names_file_key_value_and_range(tmp_path):
    p = _write(tmp_path, "[airframe]\nmass_kg = -1.0\n")
    with pytest.raises(ConfigError) as err:
        load_config(p)
    msg = str(err.value)
    assert str(p) in msg and "airframe.mass_kg" in msg and "-1.0" in msg and "[0.05, 50.0]" in msg


def test_unknown_key_is_an_error(tmp_path):
    p = _write(tmp_path, "[camera]\nfx = 400.0\n")
    with pytest.raises(ConfigError, match=r"unknown key camera\.fx"):
        load_config(p)


def test_unknown_table_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="unknown key cameras"):
        load_config(_write(tmp_path, "[cameras]\nfx_px = 400.0\n"))


@pytest.mark.parametrize("text,needle", [
    ('[camera]\nmodel = "kinect"\n', "one of"),
    ("[airframe]\ndrag_coeff_per_s = [0.1, 0.2]\n", "expected 3"),
    ('[flight]\nsetpoint_rate_hz = "fast"\n', "not a number"),
    ("[camera]\nwidth_px = 848.5\n", "not an integer"),
    ("[flight]\nsetpoint_rate_hz = nan\n", "not finite"),
    ("[airframe\n", "not valid TOML"),
])
def test_bad_values(tmp_path, text, needle):
    with pytest.raises(ConfigError, match=needle):
        load_config(_write(tmp_path, text))


def test_missing_file_names_it(tmp_path):
    with pytest.raises(ConfigError, match="nope.toml"):
        load_config(tmp_path / "nope.toml")


def test_configs_are_frozen():
    cfg = DroneConfig()
    with pytest.raises(AttributeError):
        cfg.airframe.mass_kg = 2.0  # type: ignore[misc]


def test_cli_exits_nonzero_with_one_line(tmp_path):
    p = _write(tmp_path, "[airframe]\nhover_thrust = 1.5\n")
    res = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "config", "check", str(p)],
                         capture_output=True, text=True)
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1
    assert str(p) in lines[0] and "airframe.hover_thrust" in lines[0] and "1.5" in lines[0] and "[0.05, 0.95]" in lines[0]


def test_cli_accepts_shipped_file():
    res = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "config", "check",
                          str(CALIBRATION_DIR / "sim.toml")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "ok" in res.stdout


toml_scalar = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=False, allow_infinity=False),
                        st.text(max_size=8), st.booleans())
keys = st.sampled_from(["airframe.mass_kg", "camera.fx_px", "camera.model", "flight.setpoint_rate_hz",
                        "mavlink.baud", "safety.depth_stale_s", "policy.gravity_align", "bogus.key",
                        "airframe.nonsense"])


@settings(max_examples=150, deadline=None)
@given(st.dictionaries(keys, toml_scalar, max_size=4))
def test_fuzzed_configs_load_or_raise_config_error(tmp_path_factory, entries):
    tables: dict[str, dict] = {}
    for key, value in entries.items():
        table, name = key.split(".")
        tables.setdefault(table, {})[name] = value
    import tomli_w  # noqa: PLC0415 - dev dependency only for this fuzz test

    p = tmp_path_factory.mktemp("fuzz") / "f.toml"
    p.write_bytes(tomli_w.dumps(tables).encode())
    try:
        load_config(p)
    except ConfigError as exc:
        assert str(p) in str(exc)
